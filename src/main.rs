//! The `warden` command line; the commands live in `cli/`, one module per group.

mod cli;

fn main() -> std::process::ExitCode {
    cli::main()
}
