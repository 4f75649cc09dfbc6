//! `pepper-actor`: one actor process of a run (the same as `pepper __actor`).

fn main() -> std::process::ExitCode {
    pepper_actor::process::main()
}
