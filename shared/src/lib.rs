//! Pepper's shared library: everything two processes must agree on, and the science.
//!
//! # Layout
//! - [`config`]: the experiment configuration (TOML, serde, `extends` chains, `--set` overlays,
//!   validation).
//! - [`field_error`]: the error of one bad config field (shared by every section's checks).
//! - [`digest`]: sha256 hex and the short 8-digit hashes.
//! - [`rng`]: deterministic random streams derived from (run seed, agent, episode, purpose).
//! - [`telemetry`]: tracing setup (JSON-lines trace file per process).
//! - [`env`]: FrozenLake and TileWorld environments and their renderers.
//! - [`model`]: the RSSM world model in burn, its losses and snapshot bytes.
//! - [`infer`]: fast batched inference over a snapshot's weights for the planner.
//! - [`efe`]: expected-free-energy terms and the random-shooting planner.
//! - [`prefs`]: Dirichlet preference maths (updates, Thompson samples, entropies, marginal likelihood).
//! - [`metrics`]: Hausdorff distance, preference entropy, colour shares, PCA and k-means,
//!   quantiles.
//! - [`protocol`]: message types and service names shared by all processes.
//! - [`wire`]: the one module that encodes and decodes messages (bincode 2).
//! - [`transport`]: message transport over iceoryx2 or in-process crossbeam channels.
//! - [`rundir`]: the run directory's paths and files (`config.toml`, traces, records, ...).
//! - [`runtime`]: what role processes share at start: run manifest, model kind, cancellation,
//!   heartbeats ([`runtime::Pulse`]).

pub mod config;
pub mod digest;
pub mod efe;
pub mod env;
pub mod field_error;
pub mod infer;
pub mod metrics;
pub mod model;
pub mod prefs;
pub mod protocol;
pub mod rng;
pub mod rundir;
pub mod runtime;
pub mod telemetry;
pub mod transport;
pub mod wire;
