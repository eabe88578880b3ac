//! Stacked random mutations of an input, after the havoc stage of AFL: each input is made
//! from a corpus entry by one to [`MAX_STACK`] mutations.

/// Most mutations stacked on one input.
const MAX_STACK: usize = 6;
/// Longest run inserted, deleted or copied, bytes.
const MAX_RUN: usize = 32;
/// Inputs never grow past this, bytes (a frame of small images stays below it).
pub const MAX_INPUT: usize = 1 << 16;
/// Bytes that sit on the edges of integer ranges.
const INTERESTING: [u8; 9] = [0, 1, 0x7f, 0x80, 0xff, b'-', b'9', b'.', b'e'];

/// xorshift64*: small, fast and good enough to pick mutations.
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self(seed | 1)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }

    /// A number in `0..n` (0 for n = 0).
    pub fn below(&mut self, n: usize) -> usize {
        if n == 0 {
            0
        } else {
            (self.next_u64() % n as u64) as usize
        }
    }
}

/// A new input from `base`: stacked mutations, some splicing in `other` or tokens of
/// `dictionary`.
pub fn mutate(rng: &mut Rng, base: &[u8], other: &[u8], dictionary: &[&[u8]]) -> Vec<u8> {
    let mut out = base.to_vec();
    for _ in 0..1 + rng.below(MAX_STACK) {
        mutate_once(rng, &mut out, other, dictionary);
    }
    out.truncate(MAX_INPUT);
    out
}

fn mutate_once(rng: &mut Rng, out: &mut Vec<u8>, other: &[u8], dictionary: &[&[u8]]) {
    let at = rng.below(out.len() + 1);
    match rng.below(9) {
        0 if !out.is_empty() => {
            let i = rng.below(out.len());
            out[i] ^= 1 << rng.below(8);
        }
        1 if !out.is_empty() => {
            let i = rng.below(out.len());
            out[i] = INTERESTING[rng.below(INTERESTING.len())];
        }
        2 if !out.is_empty() => {
            let i = rng.below(out.len());
            out[i] = rng.next_u64() as u8;
        }
        3 => {
            let n = 1 + rng.below(MAX_RUN);
            let bytes: Vec<u8> = (0..n).map(|_| rng.next_u64() as u8).collect();
            out.splice(at..at, bytes);
        }
        4 if !out.is_empty() => {
            let n = 1 + rng.below(MAX_RUN.min(out.len()));
            let from = rng.below(out.len() - n + 1);
            out.drain(from..from + n);
        }
        5 if !out.is_empty() => {
            // A copy of a run elsewhere in the input (repeated fields, nested tables).
            let n = 1 + rng.below(MAX_RUN.min(out.len()));
            let from = rng.below(out.len() - n + 1);
            let run = out[from..from + n].to_vec();
            out.splice(at..at, run);
        }
        6 if !other.is_empty() => {
            // Splice: this input's head, the other's tail.
            let cut = rng.below(other.len());
            out.truncate(at);
            out.extend_from_slice(&other[cut..]);
        }
        7 | 8 if !dictionary.is_empty() => {
            let token = dictionary[rng.below(dictionary.len())];
            if rng.below(2) == 0 || out.len() < token.len() {
                out.splice(at..at, token.iter().copied());
            } else {
                let i = rng.below(out.len() - token.len() + 1);
                out[i..i + token.len()].copy_from_slice(token);
            }
        }
        _ => {
            let i = rng.below(out.len() + 1);
            out.insert(i, rng.next_u64() as u8);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mutations_change_the_input_and_stay_bounded() {
        let mut rng = Rng::new(7);
        let base = b"[[token]]\nname = \"a\"\n".to_vec();
        let mut changed = 0;
        for _ in 0..1000 {
            let m = mutate(&mut rng, &base, b"role = \"robot\"", &[b"sha256"]);
            assert!(m.len() <= MAX_INPUT);
            changed += usize::from(m != base);
        }
        assert!(changed > 950, "only {changed} of 1000 inputs changed");
        let big = vec![0u8; MAX_INPUT];
        assert!(mutate(&mut rng, &big, &big, &[]).len() <= MAX_INPUT);
    }
}
