//! The bounded fuzz run of CI (`cargo test`): every target for a few seconds, which must
//! find no panic, after checking that each target's seeds are accepted (a seed the target
//! refuses would leave the mutations nothing valid to start from). The long runs are
//! `stereonav-fuzz` (see docs/BENCHMARKS.md); the regression inputs of what they found are
//! below.

use std::time::Duration;
use stereonav_fuzz::{Budget, fuzz, targets};

/// Seconds per target in CI: 9 targets × this stays well under two minutes.
const SECONDS_PER_TARGET: f64 = 6.0;

#[test]
fn every_seed_is_accepted() {
    for target in targets::all() {
        let mut run = (target.make)();
        for (i, seed) in (target.seeds)().iter().enumerate() {
            assert!(run(seed), "{}: seed {i} is refused", target.name);
        }
    }
}

#[test]
fn a_bounded_run_of_every_target_finds_nothing() {
    let seconds = std::env::var("STEREONAV_FUZZ_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(SECONDS_PER_TARGET);
    let budget = Budget {
        execs: u64::MAX,
        time: Duration::from_secs_f64(seconds),
    };
    let mut total = 0;
    for target in targets::all() {
        match fuzz(&target, budget, 0x5eed ^ total) {
            Ok(report) => {
                println!("{report:?}");
                assert!(report.execs > 0, "{}: no input ran", target.name);
                total += report.execs;
            }
            Err(finding) => panic!(
                "{finding}; replay with stereonav-fuzz --replay {} FILE, input hex {}",
                finding.target,
                stereonav_fuzz::hex_of(&finding.input)
            ),
        }
    }
    println!("{total} inputs in all");
}
