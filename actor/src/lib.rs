//! The actor: runs environments and EFE planning for its agents against a frozen model snapshot.
//!
//! # Layout
//! - [`episode`]: one episode of one agent (observe, Thompson-sample, plan, act, record).
//! - [`role`]: the actor's message loop (snapshot, assignment, preferences in; histories out).

pub mod episode;
pub mod role;
