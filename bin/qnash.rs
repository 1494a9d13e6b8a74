//! The `qnash` binary: the built-in game kinds and the library's command line.

fn main() -> std::process::ExitCode {
    qnash::cli::main()
}
