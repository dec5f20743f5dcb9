//! A small mutation fuzzer on stable Rust, for everything that reads files a user hands over (the dataset
//! readers today; map and PLY loaders can use the same driver).
//!
//! It takes one valid input and derives cases from it by a few random edits each (bit flips, bytes and
//! words replaced by values readers trip over, spans cut, copied or deleted, random bytes inserted, lines
//! swapped). Starting from a valid file keeps most cases close to what a reader accepts, so they reach its
//! deeper checks instead of all failing at the first byte. Every random choice comes from
//! [`SplitMix64`] keyed by the seed and the case number, so a failure is reproduced by those two numbers
//! alone ([`mutant`]), on any machine, with no corpus to keep.
//!
//! The check runs under [`std::panic::catch_unwind`]: a panic, whether a reader's bug or an assertion of
//! the check itself, becomes a [`FuzzFailure`] of the [`FuzzReport`] instead of ending the run, so one run
//! lists every failing case.

use dgsg_components::rng::SplitMix64;
use std::panic::{AssertUnwindSafe, catch_unwind};

/// The environment variable that overrides the number of cases a test runs (for longer runs).
pub const CASES_VARIABLE: &str = "DGSG_FUZZ_CASES";
/// The environment variable that overrides the seed (to explore other cases than the committed ones).
pub const SEED_VARIABLE: &str = "DGSG_FUZZ_SEED";

/// Bytes that readers treat specially: the ends of the byte range, signs, the letters of `nan` / `inf`,
/// digits, separators and the punctuation of JSON.
const INTERESTING_BYTES: &[u8] = b"\x00\xff\x7f\x80-+naife.0123456789 \t\n\r#{}[]\",:";

/// Words that readers parse into trouble: numbers that are not finite, overflow an integer or an `f32`,
/// underflow to zero, or are negative where sizes and indices go; and JSON values of every type.
const INTERESTING_WORDS: &[&str] = &[
    "nan",
    "NaN",
    "inf",
    "-inf",
    "infinity",
    "1e39",
    "-1e39",
    "1e308",
    "1e999",
    "1e-46",
    "-0",
    "0",
    "-1",
    "0.5",
    "255",
    "65535",
    "65536",
    "2147483648",
    "4294967295",
    "4294967296",
    "18446744073709551615",
    "18446744073709551616",
    "99999999999999999999999",
    "null",
    "true",
    "[]",
    "{}",
    "\"\"",
    "\"x\"",
    "#",
    "",
];

/// A fix applied after the edits, so that cases get past a format's integrity check and reach the
/// parser behind it (see [`repair_png_checksums`]).
pub type Repair = fn(&mut [u8]);

/// The input of case `case` of a run seeded with `seed` on `valid`: what [`fuzz_cases`] hands the check, so
/// a reported failure can be replayed alone.
pub fn mutant(seed: u64, case: u64, valid: &[u8]) -> Vec<u8> {
    let mut rng = SplitMix64::keyed(&[seed, case]);
    let mut bytes = valid.to_vec();
    // Mostly one or two edits, sometimes more: a single edit keeps a case close to valid, stacked ones reach
    // combinations no single edit makes.
    let edits = 1 + rng.index(3) + rng.index(2) * rng.index(4);
    let text = std::str::from_utf8(valid).is_ok();
    for _ in 0..edits {
        mutate(&mut rng, &mut bytes, text);
    }
    bytes
}

/// The input of case `case` of [`fuzz_cases_repaired`]: the [`mutant`], repaired when the case number is
/// odd (even cases keep testing the integrity check itself).
pub fn repaired_mutant(seed: u64, case: u64, valid: &[u8], repair: Repair) -> Vec<u8> {
    let mut bytes = mutant(seed, case, valid);
    if case % 2 == 1 {
        repair(&mut bytes);
    }
    bytes
}

/// One random edit of `bytes`. `text` enables the edits that only make sense for line-based or word-based
/// files (line swaps, word replacement).
pub fn mutate(rng: &mut SplitMix64, bytes: &mut Vec<u8>, text: bool) {
    let kinds = if text { 10 } else { 7 };
    let len = bytes.len();
    match rng.index(kinds) {
        0 if len > 0 => {
            let at = rng.index(len);
            bytes[at] ^= 1 << rng.index(8);
        }
        1 if len > 0 => {
            let at = rng.index(len);
            bytes[at] = INTERESTING_BYTES[rng.index(INTERESTING_BYTES.len())];
        }
        2 => bytes.truncate(rng.index(len + 1)),
        3 if len > 0 => {
            let (start, end) = span(rng, len);
            let copy = bytes[start..end].to_vec();
            let at = rng.index(len + 1);
            bytes.splice(at..at, copy);
        }
        4 if len > 0 => {
            let (start, end) = span(rng, len);
            bytes.drain(start..end);
        }
        5 => {
            let at = rng.index(len + 1);
            let count = 1 + rng.index(8);
            let random: Vec<u8> = (0..count).map(|_| rng.next_u64() as u8).collect();
            bytes.splice(at..at, random);
        }
        6 if len > 0 => {
            // Multi-byte integers (PNG chunk lengths, image sizes) at their extremes.
            let at = rng.index(len);
            let value: u32 = [0, 1, 0x7fff_ffff, 0x8000_0000, 0xffff_ffff, 0xffff][rng.index(6)];
            for (k, b) in value.to_be_bytes().iter().enumerate() {
                if let Some(slot) = bytes.get_mut(at + k) {
                    *slot = *b;
                }
            }
        }
        7 => swap_lines(rng, bytes),
        8 => replace_word(rng, bytes),
        9 => {
            let at = rng.index(len + 1);
            let word = INTERESTING_WORDS[rng.index(INTERESTING_WORDS.len())];
            bytes.splice(at..at, word.bytes());
        }
        // An edit that needs bytes, on an empty input: grow it instead.
        _ => bytes.push(INTERESTING_BYTES[rng.index(INTERESTING_BYTES.len())]),
    }
}

/// A random non-empty span of at most 16 bytes in `0..len` (`len` > 0).
fn span(rng: &mut SplitMix64, len: usize) -> (usize, usize) {
    let start = rng.index(len);
    let end = (start + 1 + rng.index(16)).min(len);
    (start, end)
}

/// Swaps two lines, or duplicates or deletes one (lines end at `\n`; the last may lack it).
fn swap_lines(rng: &mut SplitMix64, bytes: &mut Vec<u8>) {
    let mut lines: Vec<Vec<u8>> = bytes.split_inclusive(|&b| b == b'\n').map(<[u8]>::to_vec).collect();
    if lines.is_empty() {
        return;
    }
    let (a, b) = (rng.index(lines.len()), rng.index(lines.len()));
    match rng.index(3) {
        0 => lines.swap(a, b),
        1 => {
            let copy = lines[a].clone();
            lines.insert(b, copy);
        }
        _ => {
            lines.remove(a);
        }
    }
    *bytes = lines.concat();
}

/// Replaces one whitespace-separated word (a number of a pose line, a JSON value with its comma) by an
/// interesting one.
fn replace_word(rng: &mut SplitMix64, bytes: &mut Vec<u8>) {
    let mut words = Vec::new();
    let mut start = None;
    for (i, b) in bytes.iter().enumerate() {
        match (b.is_ascii_whitespace(), start) {
            (false, None) => start = Some(i),
            (true, Some(s)) => {
                words.push((s, i));
                start = None;
            }
            _ => {}
        }
    }
    if let Some(s) = start {
        words.push((s, bytes.len()));
    }
    if words.is_empty() {
        return;
    }
    let (start, end) = words[rng.index(words.len())];
    let word = INTERESTING_WORDS[rng.index(INTERESTING_WORDS.len())];
    // Keep a trailing comma, so that a JSON value is replaced and the document's shape mostly kept.
    let keep_comma = bytes[end - 1] == b',' && rng.chance(0.5);
    let mut replacement = word.as_bytes().to_vec();
    if keep_comma {
        replacement.push(b',');
    }
    bytes.splice(start..end, replacement);
}

/// A case whose check panicked: enough to replay it ([`mutant`] or [`repaired_mutant`] of `seed`, `case`
/// and the valid input) and what it said.
#[derive(Clone, Debug)]
pub struct FuzzFailure {
    pub seed: u64,
    pub case: u64,
    pub message: String,
    pub input: Vec<u8>,
}

/// What a run did: how many cases ran, and those that panicked.
#[derive(Clone, Debug, Default)]
pub struct FuzzReport {
    pub cases: u64,
    pub failures: Vec<FuzzFailure>,
}

impl FuzzReport {
    /// Adds another run's cases and failures (one report for several files of a reader).
    pub fn absorb(&mut self, other: FuzzReport) {
        self.cases += other.cases;
        self.failures.extend(other.failures);
    }

    /// Panics listing every failure, when there is one.
    #[track_caller]
    pub fn assert_no_failures(&self, target: &str) {
        if !self.failures.is_empty() {
            panic!("{target}: {self}");
        }
    }
}

/// `2 of 300 cases failed (replay one with dgsg::fuzz::mutant …)`, then a line for each failure.
impl std::fmt::Display for FuzzReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} of {} cases failed", self.failures.len(), self.cases)?;
        if self.failures.is_empty() {
            return Ok(());
        }
        write!(f, " (replay one with dgsg::fuzz::mutant(seed, case, valid), or repaired_mutant):")?;
        for failure in &self.failures {
            let shown: String = String::from_utf8_lossy(&failure.input).chars().take(200).collect();
            write!(f, "\n  seed {} case {}: {}\n    input: {shown:?}", failure.seed, failure.case, failure.message)?;
        }
        Ok(())
    }
}

/// Runs `check` on `cases` mutants of `valid` (cases 0, 1, … of `seed`), catching panics. The check should
/// itself panic (assert) when an input is handled wrongly, e.g. an error that names no file.
pub fn fuzz_cases(seed: u64, cases: u64, valid: &[u8], check: impl FnMut(&[u8])) -> FuzzReport {
    run_cases(seed, cases, |case| mutant(seed, case, valid), check)
}

/// [`fuzz_cases`] with `repair` applied to every other case ([`repaired_mutant`]).
pub fn fuzz_cases_repaired(
    seed: u64,
    cases: u64,
    valid: &[u8],
    repair: Repair,
    check: impl FnMut(&[u8]),
) -> FuzzReport {
    run_cases(seed, cases, |case| repaired_mutant(seed, case, valid, repair), check)
}

fn run_cases(seed: u64, cases: u64, input_of: impl Fn(u64) -> Vec<u8>, mut check: impl FnMut(&[u8])) -> FuzzReport {
    let mut report = FuzzReport { cases, failures: Vec::new() };
    for case in 0..cases {
        let input = input_of(case);
        // Each case writes whatever it reads afresh, so a panic leaves nothing half-changed that a later case
        // would observe; hence AssertUnwindSafe.
        if let Err(payload) = catch_unwind(AssertUnwindSafe(|| check(&input))) {
            report.failures.push(FuzzFailure { seed, case, message: panic_message(payload.as_ref()), input });
        }
    }
    report
}

/// Recomputes the CRC of every whole chunk of a PNG, so that an edited chunk reaches the decoder instead of
/// stopping at its checksum. Bytes that no longer parse as chunks (a cut file) are left as they are.
pub fn repair_png_checksums(bytes: &mut [u8]) {
    const SIGNATURE: usize = 8;
    let mut at = SIGNATURE;
    // Length (4), type (4), data (length), CRC (4) over type and data.
    while at + 12 <= bytes.len() {
        let length = u32::from_be_bytes([bytes[at], bytes[at + 1], bytes[at + 2], bytes[at + 3]]) as usize;
        let Some(crc_at) = (at + 8).checked_add(length).filter(|&c| c + 4 <= bytes.len()) else {
            return;
        };
        let crc = crc32(&bytes[at + 4..crc_at]);
        bytes[crc_at..crc_at + 4].copy_from_slice(&crc.to_be_bytes());
        at = crc_at + 4;
    }
}

/// CRC-32 (IEEE 802.3, as PNG and zlib use it), bit by bit: inputs here are a few kilobytes.
pub fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &b in bytes {
        crc ^= b as u32;
        for _ in 0..8 {
            crc = if crc & 1 == 1 { (crc >> 1) ^ 0xEDB8_8320 } else { crc >> 1 };
        }
    }
    !crc
}

/// The text a panic carried (`panic!` with a literal or a formatted message), else a placeholder.
pub fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    match (payload.downcast_ref::<&str>(), payload.downcast_ref::<String>()) {
        (Some(s), _) => (*s).to_string(),
        (_, Some(s)) => s.clone(),
        _ => "(a panic without a text message)".to_string(),
    }
}

/// The case count: `DGSG_FUZZ_CASES` when set to a number, else `default`.
pub fn cases_from_env(default: u64) -> u64 {
    number_from_env(CASES_VARIABLE).unwrap_or(default)
}

/// The seed: `DGSG_FUZZ_SEED` when set to a number, else `default`.
pub fn seed_from_env(default: u64) -> u64 {
    number_from_env(SEED_VARIABLE).unwrap_or(default)
}

fn number_from_env(name: &str) -> Option<u64> {
    let value = std::env::var(name).ok()?;
    match value.trim().parse() {
        Ok(n) => Some(n),
        // A typo must not silently run the default: the user asked for something else.
        Err(_) => panic!("{name} is `{value}`, expected a whole number"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_case_is_a_function_of_the_seed_and_its_number() {
        let valid = b"0 1.5 2 3 0 0 0 1\n1 1.6 2 3 0 0 0 1\n";
        assert_eq!(mutant(7, 3, valid), mutant(7, 3, valid));
        let distinct: std::collections::BTreeSet<Vec<u8>> = (0..50).map(|c| mutant(7, c, valid)).collect();
        assert!(distinct.len() > 40, "cases should differ: {}", distinct.len());
        assert!((0..50).any(|c| mutant(7, c, valid) != mutant(8, c, valid)));
    }

    #[test]
    fn every_edit_works_on_empty_and_tiny_inputs() {
        let mut rng = SplitMix64::new(1);
        for text in [false, true] {
            for start in [&b""[..], b"x", b"\n", b"a b,\n"] {
                for _ in 0..200 {
                    let mut bytes = start.to_vec();
                    mutate(&mut rng, &mut bytes, text);
                }
            }
        }
    }

    #[test]
    fn panics_are_collected_with_their_case_and_message() {
        let valid = b"0 1 2\n3 4 5\n";
        let report = fuzz_cases(5, 40, valid, |input| {
            assert!(input.len() < 4, "long input");
        });
        assert_eq!(report.cases, 40);
        assert!(report.failures.len() > 30, "{report}");
        for failure in &report.failures {
            assert_eq!(failure.message, "long input");
            assert_eq!(failure.input, mutant(5, failure.case, valid));
        }
        assert!(report.to_string().contains("seed 5 case"), "{report}");
    }

    #[test]
    fn png_checksums_are_repaired_after_an_edit() {
        assert_eq!(crc32(b"IEND"), 0xAE42_6082);
        let mut png = Vec::new();
        image::GrayImage::new(3, 2).write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png).unwrap();
        // Byte 16 is the high byte of IHDR's width: 3 becomes 0x01000003, which the checksum then admits.
        png[16] = 1;
        assert!(image::load_from_memory(&png).is_err());
        repair_png_checksums(&mut png);
        let dimensions =
            image::ImageReader::new(std::io::Cursor::new(&png)).with_guessed_format().unwrap().into_dimensions();
        assert_eq!(dimensions.unwrap(), (0x0100_0003, 2));
    }
}
