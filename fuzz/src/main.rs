//! `stereonav-fuzz`: fuzzes stereonav's inputs on the stable toolchain.
//!
//! ```text
//! stereonav-fuzz [--seconds S] [--execs N] [--seed X] [--findings DIR] [TARGET ...]
//! stereonav-fuzz --replay TARGET FILE     (a finding's input, hex or raw bytes)
//! stereonav-fuzz --list
//! ```
//! Each target runs for S seconds or N inputs, whichever comes first (defaults: 10 s,
//! unlimited). A finding (a panic) is written to DIR (default `fuzz/findings`) as
//! `TARGET-<hash>.hex` and the command exits 1; a hang aborts the process with the input
//! printed. Prints one line per target and a total.

use anyhow::{Context, Result, bail};
use clap::Parser;
use std::path::PathBuf;
use std::time::Duration;
use stereonav_fuzz::{Budget, fuzz, targets};

#[derive(Parser, Debug)]
#[command(
    name = "stereonav-fuzz",
    about = "Fuzz stereonav's inputs (stable toolchain)"
)]
struct Args {
    /// Seconds per target.
    #[arg(long, default_value_t = 10.0)]
    seconds: f64,
    /// Inputs per target at most.
    #[arg(long, default_value_t = u64::MAX)]
    execs: u64,
    /// Seed of the mutations (a run is repeatable with the same seed and budget in inputs).
    #[arg(long, default_value_t = 0x5eed)]
    seed: u64,
    /// Where findings are written.
    #[arg(long, default_value = "fuzz/findings")]
    findings: PathBuf,
    /// Runs one input through TARGET: --replay TARGET FILE.
    #[arg(long, num_args = 2, value_names = ["TARGET", "FILE"])]
    replay: Option<Vec<String>>,
    /// Lists the targets.
    #[arg(long)]
    list: bool,
    /// Targets to run (default: all).
    targets: Vec<String>,
}

fn main() -> Result<()> {
    let args = Args::parse();
    let all = targets::all();
    if args.list {
        for t in &all {
            println!("{:<14} {}", t.name, t.what);
        }
        return Ok(());
    }
    if let Some(replay) = &args.replay {
        return replay_one(&all, &replay[0], &replay[1]);
    }
    for name in &args.targets {
        if !all.iter().any(|t| t.name == name) {
            bail!("no target {name:?}: see --list");
        }
    }
    if !(args.seconds.is_finite() && args.seconds > 0.0) {
        bail!("--seconds must be a positive number, not {}", args.seconds);
    }
    let budget = Budget {
        execs: args.execs,
        time: Duration::from_secs_f64(args.seconds),
    };
    let mut total = 0u64;
    // A caught panic is reported with its input; the default hook would print each too.
    std::panic::set_hook(Box::new(|_| {}));
    for target in all
        .iter()
        .filter(|t| args.targets.is_empty() || args.targets.iter().any(|n| n == t.name))
    {
        match fuzz(target, budget, args.seed) {
            Ok(r) => {
                total += r.execs;
                println!(
                    "{:<14} {:>9} execs in {:>6.1} s ({:>7.0}/s), {:>8} accepted, corpus {}",
                    r.target,
                    r.execs,
                    r.seconds,
                    r.execs as f64 / r.seconds.max(1e-9),
                    r.accepted,
                    r.corpus
                );
            }
            Err(finding) => {
                std::fs::create_dir_all(&args.findings)
                    .with_context(|| format!("cannot create {}", args.findings.display()))?;
                let hash = finding
                    .input
                    .iter()
                    .fold(0xcbf2_9ce4_8422_2325u64, |h, &b| {
                        (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
                    });
                let path = args
                    .findings
                    .join(format!("{}-{hash:016x}.hex", finding.target));
                std::fs::write(&path, stereonav_fuzz::hex_of(&finding.input))
                    .with_context(|| format!("cannot write {}", path.display()))?;
                bail!("{finding}; input written to {}", path.display());
            }
        }
    }
    println!("total {total} execs, no panic and no hang");
    Ok(())
}

fn replay_one(all: &[targets::Target], name: &str, file: &str) -> Result<()> {
    let target = all
        .iter()
        .find(|t| t.name == name)
        .with_context(|| format!("no target {name:?}: see --list"))?;
    let bytes = std::fs::read(file).with_context(|| format!("cannot read {file}"))?;
    let input = std::str::from_utf8(&bytes)
        .ok()
        .and_then(stereonav_fuzz::from_hex)
        .unwrap_or(bytes);
    let accepted = (target.make)()(&input);
    println!(
        "{name}: {} bytes {}",
        input.len(),
        if accepted { "accepted" } else { "rejected" }
    );
    Ok(())
}
