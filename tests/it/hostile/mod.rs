//! Hostile input that must be refused cleanly with the reason, leaving the server up and
//! nothing written: oversize declared spaces, policy artifacts that try to escape the data
//! directory, inference calls above the size limits. (The decompression bomb's memory bound
//! is measured alone in `tests/hostile/memory.rs`.)

mod artifacts;
mod inference;
mod ingest;
mod isolation;
mod streams;
mod transport;
