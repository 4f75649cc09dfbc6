//! `pepper config`: print the resolved config (after `extends`, `--set` overlays and
//! validation), optionally with the sweep's agents.

use anyhow::Context;
use clap::Args;

use super::ConfigSource;

/// Arguments of `pepper config`.
#[derive(Debug, Args)]
pub struct ConfigArgs {
    /// The config and overlays.
    #[command(flatten)]
    pub source: ConfigSource,
    /// Also list the agents (cells x seeds) of the sweep.
    #[arg(long)]
    pub agents: bool,
}

/// `pepper config`.
pub fn run(args: &ConfigArgs) -> anyhow::Result<()> {
    let cfg = args.source.load()?;
    print!("{}", cfg.to_toml_string());
    if args.agents {
        for spec in cfg.agents() {
            let line = serde_json::to_string(&spec).context("encoding agent")?;
            println!("# {line}");
        }
    }
    Ok(())
}
