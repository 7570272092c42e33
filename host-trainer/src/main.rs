//! `robocluster`: the command-line front end.
use clap::{Parser, Subcommand};

/// Learned task distribution for a robotic cluster of USVs (Gautier et al., T-ASE 2022).
#[derive(Parser, Debug)]
#[command(name = "robocluster", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Reproduce the paper's experiments (section VI) and write a report.
    Reproduce,
}

fn main() -> anyhow::Result<()> {
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("warn")).init();
    let cli = Cli::parse();
    match cli.command {
        Command::Reproduce => {
            anyhow::bail!("reproduce: not implemented yet (issue 7)");
        }
    }
}
