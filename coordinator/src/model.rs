//! Planning models of a run, as the coordinator sees them.
//!
//! The actors build their planning model from the learner's snapshot; the code lives in
//! [`pepper_actor::model`] because the actor process (spawned as `pepper __actor` or run as the
//! standalone `pepper-actor`) needs it and the actor crate cannot depend on the coordinator. It is
//! re-exported here under the names the coordinator's commands use:
//!
//! - [`load_planning_model`]: the trained world model's snapshot -> fast batched inference;
//! - [`TabularModel`]: the perfect FrozenLake model of [`ModelKind::Tabular`];
//! - [`planning_model`]: the model of a run's [`ModelKind`].

pub use pepper_actor::model::{device, load_planning_model, planning_dims, planning_model};
pub use pepper_learner::process::pref_dims;
pub use pepper_shared::infer::tabular::TabularModel;
pub use pepper_shared::runtime::ModelKind;
