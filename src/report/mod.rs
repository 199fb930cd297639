//! Reports: plots and tables shared by `warden demo` and `warden report …`.

pub mod copo_neural;
pub mod copo_table;
pub mod plot;
pub mod sdqc_table;
pub mod table;
