//! The actor: runs environments and EFE planning for its agents against a frozen model snapshot.
//!
//! # Layout
//! - [`episode`]: an agent resolved once per assignment ([`episode::AgentPlan`]) and one episode
//!   of it (observe, Thompson-sample, plan, act, record).
//! - [`role`]: the actor's message loop (snapshot, assignment, preferences in; histories out).
//! - [`model`]: the planning models an actor builds from the snapshot (trained or tabular).
//! - [`process`]: the actor as a process of its own (arguments, tracing, transport, signals).

pub mod episode;
pub mod model;
pub mod process;
pub mod role;
