//! The actor: runs environments and EFE planning for its agents against a frozen model snapshot.
//!
//! # Layout
//! - [`episode`]: one episode of one agent (observe, Thompson-sample, plan, act, record).

// `episode` is wired in once the protocol module lands.
