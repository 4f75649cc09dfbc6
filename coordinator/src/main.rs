//! The `pepper` binary: a thin wrapper over [`pepper_coordinator::cli`].

fn main() -> std::process::ExitCode {
    pepper_coordinator::cli::main()
}
