//! `warden env`: the built-in constrained environments.

use anyhow::Result;

#[derive(clap::Subcommand)]
pub enum EnvCmd {
    /// List the built-in environments with their parameters and normalization constants.
    List,
}

pub fn run(cmd: EnvCmd) -> Result<()> {
    match cmd {
        EnvCmd::List => list(),
    }
}

fn list() -> Result<()> {
    for name in warden::env::NAMES {
        let env = warden::env::make(name, &warden::env::Params::default())?;
        let r = env.reference();
        println!("{name}");
        println!("  params (defaults)  {}", env.params());
        println!("  observation_space  {}", env.observation_space().canonical_json());
        println!("  action_space       {}", env.action_space().canonical_json());
        println!(
            "  cost threshold κ   {}   reference returns [{}, {}]",
            r.cost_threshold, r.reward_min, r.reward_max
        );
    }
    Ok(())
}
