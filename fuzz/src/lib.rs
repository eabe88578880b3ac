//! A fuzz harness on the stable toolchain for every input stereonav takes from outside:
//! StereoFrame bytes (decoded, validated and run through a service engine on small
//! images), PNG bytes, camera.json, the pipeline's CONFIG.toml (parsed and built into a
//! pipeline), scene TOML, GRID.json (parsed and planned on), the CDR `nav_msgs/Odometry`
//! decoder and TOKENS.toml.
//!
//! Each target starts from valid seeds ([`targets`]) and runs inputs made from them by
//! stacked random mutations ([`mutate`]: bit flips, interesting bytes, inserted and deleted
//! runs, copies within the input, splices of another corpus entry, tokens of the target's
//! dictionary). There is no coverage feedback (that needs a nightly toolchain); instead an
//! input the target accepts joins the corpus, so mutations build on valid inputs rather
//! than wandering off into bytes every parser refuses at the first field.
//!
//! A finding is a panic (caught, with the input) or an input that runs longer than the
//! hang limit (the watchdog prints it and aborts the process).

pub mod mutate;
pub mod targets;

use std::panic::AssertUnwindSafe;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// An input that runs longer than this is a hang: the slowest valid inputs (a frame's
/// pipeline in a debug build) take well under a second.
pub const HANG_LIMIT: Duration = Duration::from_secs(20);
/// Most corpus entries kept per target: enough variety, and a random pick stays cheap.
const MAX_CORPUS: usize = 512;

/// How long to fuzz one target: whichever comes first.
#[derive(Debug, Clone, Copy)]
pub struct Budget {
    pub execs: u64,
    pub time: Duration,
}

/// What a run of one target did.
#[derive(Debug, Clone)]
pub struct Report {
    pub target: &'static str,
    pub execs: u64,
    /// Inputs the target accepted (valid after mutation).
    pub accepted: u64,
    pub corpus: usize,
    pub seconds: f64,
}

/// A panic, with the input that caused it.
#[derive(Debug, Clone)]
pub struct Finding {
    pub target: &'static str,
    pub input: Vec<u8>,
    pub message: String,
}

impl std::fmt::Display for Finding {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{}: panic on a {}-byte input: {}",
            self.target,
            self.input.len(),
            self.message
        )
    }
}

/// Fuzzes `target` within `budget` from the RNG seed `seed`.
pub fn fuzz(target: &targets::Target, budget: Budget, seed: u64) -> Result<Report, Finding> {
    let mut run = (target.make)();
    let mut corpus: Vec<Vec<u8>> = (target.seeds)();
    let mut rng = mutate::Rng::new(seed);
    let watchdog = Watchdog::start(target.name);
    let started = Instant::now();
    let (mut execs, mut accepted) = (0u64, 0u64);
    // Every seed once as it is, then mutations.
    let mut pending: Vec<Vec<u8>> = corpus.clone();
    while execs < budget.execs && started.elapsed() < budget.time {
        let input = pending.pop().unwrap_or_else(|| {
            let base = &corpus[rng.below(corpus.len())];
            let other = &corpus[rng.below(corpus.len())];
            mutate::mutate(&mut rng, base, other, target.dictionary)
        });
        watchdog.begin(&input);
        let outcome = std::panic::catch_unwind(AssertUnwindSafe(|| run(&input)));
        watchdog.end();
        execs += 1;
        match outcome {
            Ok(true) => {
                accepted += 1;
                if corpus.len() < MAX_CORPUS {
                    corpus.push(input);
                } else {
                    let slot = rng.below(MAX_CORPUS);
                    corpus[slot] = input;
                }
            }
            Ok(false) => {}
            Err(panic) => {
                return Err(Finding {
                    target: target.name,
                    input,
                    message: panic_message(&*panic),
                });
            }
        }
    }
    Ok(Report {
        target: target.name,
        execs,
        accepted,
        corpus: corpus.len(),
        seconds: started.elapsed().as_secs_f64(),
    })
}

fn panic_message(panic: &(dyn std::any::Any + Send)) -> String {
    panic
        .downcast_ref::<&str>()
        .map(|s| (*s).to_owned())
        .or_else(|| panic.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "no message".to_owned())
}

/// Aborts the process, printing the input, when one input runs past [`HANG_LIMIT`].
struct Watchdog {
    /// Milliseconds since `epoch` at which the running input began; 0 when idle.
    began_ms: Arc<AtomicU64>,
    input: Arc<std::sync::Mutex<Vec<u8>>>,
    epoch: Instant,
}

impl Watchdog {
    fn start(target: &'static str) -> Self {
        let dog = Self {
            began_ms: Arc::new(AtomicU64::new(0)),
            input: Arc::new(std::sync::Mutex::new(Vec::new())),
            epoch: Instant::now(),
        };
        let (began, input, epoch) = (dog.began_ms.clone(), dog.input.clone(), dog.epoch);
        std::thread::spawn(move || {
            loop {
                std::thread::sleep(Duration::from_millis(250));
                let b = began.load(Ordering::Relaxed);
                if Arc::strong_count(&began) == 1 {
                    return;
                }
                let now = epoch.elapsed().as_millis() as u64;
                if b != 0 && now.saturating_sub(b) > HANG_LIMIT.as_millis() as u64 {
                    let bytes = input.lock().map(|i| i.clone()).unwrap_or_default();
                    eprintln!(
                        "stereonav-fuzz: {target}: an input ran longer than {} s (hang); hex: {}",
                        HANG_LIMIT.as_secs(),
                        hex_of(&bytes)
                    );
                    std::process::abort();
                }
            }
        });
        dog
    }

    fn begin(&self, input: &[u8]) {
        if let Ok(mut i) = self.input.lock() {
            i.clear();
            i.extend_from_slice(input);
        }
        let now = (self.epoch.elapsed().as_millis() as u64).max(1);
        self.began_ms.store(now, Ordering::Relaxed);
    }

    fn end(&self) {
        self.began_ms.store(0, Ordering::Relaxed);
    }
}

/// Lower-case hex of bytes (findings are printed so, and read back with [`from_hex`]).
pub fn hex_of(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Bytes of a hex string; `None` when it is not hex.
pub fn from_hex(text: &str) -> Option<Vec<u8>> {
    let text = text.trim();
    if !text.len().is_multiple_of(2) {
        return None;
    }
    (0..text.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(text.get(i..i + 2)?, 16).ok())
        .collect()
}
