//! The actor: runs environments and EFE planning for its agents against a frozen model snapshot,
//! and collects the training episodes of a distributed world-model training.
//!
//! # Layout
//! - [`episode`]: an agent resolved once per assignment ([`episode::AgentPlan`]) and one episode
//!   of it (observe, Thompson-sample, plan, act, record).
//! - [`role`]: the actor's message loop (snapshot, assignment, preferences in; histories out).
//! - [`model`]: the planning models an actor builds from the snapshot (trained or tabular).
//! - [`process`]: the actor as a process of its own (arguments, tracing, transport, signals).
//! - [`collect`]: the collector, the actor of a distributed training run (assigned random-policy
//!   training episodes out, heartbeats while idle and between episodes); its process glue is
//!   `pepper_coordinator::training::dist`, which knows the training run's transport.

pub mod collect;
pub mod episode;
pub mod model;
pub mod process;
pub mod role;
