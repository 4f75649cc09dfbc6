//! coordinator

pub mod env_cmd;
