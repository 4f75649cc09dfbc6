//! The `pepper` binary: a thin wrapper over [`pepper_coordinator::cli`].
//!
//! Its heap is mimalloc's: training and planning allocate and free many short-lived tensors of
//! a few hundred KiB, which the system allocator serves with fresh mappings (page faults and
//! zeroing on every update); mimalloc keeps them in its own pages.

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> std::process::ExitCode {
    pepper_coordinator::cli::main()
}
