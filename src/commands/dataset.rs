//! Placeholder until this command lands.
use super::{Context, Outcome};

#[derive(Debug, clap::Subcommand)]
pub enum DatasetCommand {}

pub fn run(_cmd: &DatasetCommand, _ctx: &Context) -> anyhow::Result<Outcome> {
    anyhow::bail!("this command is not built yet")
}
