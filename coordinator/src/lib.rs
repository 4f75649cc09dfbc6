//! coordinator

pub mod env_cmd;
pub mod train_cmd;
