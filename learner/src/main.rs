//! `pepper-learner`: the learner process of a run (the same as `pepper __learner`).

fn main() -> std::process::ExitCode {
    pepper_learner::process::main()
}
