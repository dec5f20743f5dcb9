//! CLIP's byte-level BPE tokenizer (OpenAI CLIP's `simple_tokenizer.py`, open_clip's `SimpleTokenizer`), so that
//! text queries can be fed to a CLIP text encoder without Python.
//!
//! What it reproduces, in order:
//! 1. the part of `ftfy.fix_text` that matters for typed queries: HTML entities decoded once more on lines without
//!    a `<` (ftfy's `unescape_html="auto"`), C1 controls read as Windows-1252, Latin ligatures split (ﬁ → fi),
//!    fullwidth ASCII made halfwidth (Ｈ → H, U+3000 → space), curly quotes straightened (’ → '), the control
//!    characters ftfy strips removed, and combining accents after a Latin, Greek or Cyrillic letter composed
//!    (the common case of ftfy's NFC normalization);
//! 2. `html.unescape` twice: named entities (the legacy Latin-1 set, which HTML also accepts without the
//!    semicolon, and a few dozen common others), `&#NNN;` and `&#xHH;` with HTML's replacements for invalid
//!    code points;
//! 3. whitespace collapsed to single spaces and stripped, then lower case (open_clip's default `clean="lower"`);
//! 4. the pre-tokenization regex
//!    `<\|startoftext\|>|<\|endoftext\|>|'s|'t|'re|'ve|'m|'ll|'d|[\p{L}]+|[\p{N}]|[^\s\p{L}\p{N}]+`
//!    (case-insensitive), matched by hand: at each position the alternatives are tried in order;
//! 5. each piece's UTF-8 bytes mapped to printable characters (`bytes_to_unicode`), the last one carrying `</w>`,
//!    and merged pairwise, the lowest-ranked pair first, every occurrence of it left to right.
//!
//! Vocabulary ids: the 256 byte characters in `bytes_to_unicode` order, the same with `</w>`, each merge joined,
//! then `<|startoftext|>` and `<|endoftext|>` (49406 and 49407 for the released vocabulary).
//!
//! Left out, so text that needs them can tokenize differently from upstream: the rest of ftfy (mojibake repair
//! such as "cafÃ©" → "café", NFC beyond accents on Latin, Greek and Cyrillic letters, halfwidth katakana and
//! hangul, all-caps entity names such as `&EACUTE;`); HTML5 entity names beyond the table below (`&checkmark;`);
//! and exact Unicode general categories (see [`is_letter`]: words in Indic scripts, whose vowel signs upstream
//! splits off, differ). open_clip 4.3.0 spells its special tokens `<start_of_text>` / `<end_of_text>` in the text
//! pattern; this follows OpenAI's `<|startoftext|>` / `<|endoftext|>` (the ids are the same, 49406 and 49407).

use std::collections::HashMap;
use std::io::Read;
use std::path::Path;
use std::sync::Mutex;

use anyhow::{Context, bail};

const START_OF_TEXT: &str = "<|startoftext|>";
const END_OF_TEXT: &str = "<|endoftext|>";
const END_OF_WORD: &str = "</w>";
/// Upstream's merge count, 49152 - 256 - 2 = 48894: with the 512 byte symbols and the 2 special tokens that makes
/// the 49408 ids CLIP's text encoder embeds.
const MAX_MERGES: usize = 49152 - 256 - 2;
/// Words seen are cached; arbitrary input must not grow the cache without bound in a long-running process.
const MAX_CACHED_WORDS: usize = 1 << 16;

/// Thread-safe: words are cached behind a mutex, so one tokenizer can serve every query.
pub struct ClipTokenizer {
    encoder: HashMap<String, u32>,
    merge_ranks: HashMap<(String, String), u32>,
    byte_chars: [char; 256],
    cache: Mutex<HashMap<String, Vec<u32>>>,
    start_of_text: u32,
    end_of_text: u32,
}

impl ClipTokenizer {
    /// Reads the merges file: OpenAI/open_clip's `bpe_simple_vocab_16e6.txt.gz` (gzip, detected by the magic
    /// bytes, not the name) or plain text, or Hugging Face's `merges.txt` (same format: a header line, then one
    /// "a b" merge per line). The first line is a header and skipped; CLIP uses the first 49152 - 256 - 2 = 48894
    /// merges (fewer if the file has fewer). Errors name the file and the line number and what was expected.
    pub fn from_file(path: &Path) -> anyhow::Result<Self> {
        let raw = std::fs::read(path).with_context(|| format!("reading CLIP merges {}", path.display()))?;
        let bytes = if raw.starts_with(&[0x1f, 0x8b]) {
            let mut unpacked = Vec::new();
            flate2::read::MultiGzDecoder::new(raw.as_slice())
                .read_to_end(&mut unpacked)
                .with_context(|| format!("{}: not a valid gzip stream", path.display()))?;
            unpacked
        } else {
            raw
        };
        let text = match String::from_utf8(bytes) {
            Ok(text) => text,
            Err(error) => {
                let valid = &error.as_bytes()[..error.utf8_error().valid_up_to()];
                let line = valid.iter().filter(|&&b| b == b'\n').count() + 1;
                bail!("{}: line {line}: expected UTF-8 text", path.display());
            }
        };
        Self::from_merges_text(&text, &path.display().to_string())
    }

    /// From the merges text directly (a header line, then "a b" per line); `source` names it in errors.
    pub fn from_merges_text(text: &str, source: &str) -> anyhow::Result<Self> {
        if text.is_empty() {
            bail!("{source}: empty; expected a header line, then one \"a b\" merge per line");
        }
        let mut merges = Vec::new();
        for (index, line) in text.split('\n').enumerate().skip(1) {
            if merges.len() == MAX_MERGES {
                break;
            }
            let mut fields = line.split_whitespace();
            let (Some(first), second, rest) = (fields.next(), fields.next(), fields.next()) else {
                // A trailing newline leaves one empty line; upstream would add an empty token nothing can match.
                continue;
            };
            match (second, rest) {
                (Some(second), None) => merges.push((first.to_owned(), second.to_owned())),
                _ => bail!(
                    "{source}: line {}: expected a merge, two symbols separated by a space, found {:?}",
                    index + 1,
                    line.trim_end()
                ),
            }
        }

        let byte_chars = bytes_to_unicode();
        let mut vocab: Vec<String> = byte_order().iter().map(|&b| byte_chars[b as usize].to_string()).collect();
        vocab.extend(byte_order().iter().map(|&b| format!("{}{END_OF_WORD}", byte_chars[b as usize])));
        vocab.extend(merges.iter().map(|(first, second)| format!("{first}{second}")));
        vocab.push(START_OF_TEXT.to_owned());
        vocab.push(END_OF_TEXT.to_owned());
        // Later duplicates win, as in upstream's dict(zip(vocab, range(len(vocab)))).
        let encoder: HashMap<String, u32> = vocab.into_iter().zip(0u32..).collect();
        let merge_ranks: HashMap<(String, String), u32> = merges.into_iter().zip(0u32..).collect();
        Ok(Self {
            start_of_text: encoder[START_OF_TEXT],
            end_of_text: encoder[END_OF_TEXT],
            encoder,
            merge_ranks,
            byte_chars,
            cache: Mutex::new(HashMap::new()),
        })
    }

    /// 49408 for the released vocabulary.
    pub fn vocab_size(&self) -> usize {
        self.encoder.len()
    }

    pub fn start_of_text(&self) -> u32 {
        self.start_of_text
    }

    pub fn end_of_text(&self) -> u32 {
        self.end_of_text
    }

    /// BPE ids of the text, without start/end tokens (what open_clip's `SimpleTokenizer.encode` returns).
    pub fn encode(&self, text: &str) -> Vec<u32> {
        let cleaned = clean_text(text);
        let mut ids = Vec::new();
        let mut piece_chars = String::new();
        for piece in PreTokens::new(&cleaned) {
            match piece {
                START_OF_TEXT => ids.push(self.start_of_text),
                END_OF_TEXT => ids.push(self.end_of_text),
                _ => {
                    piece_chars.clear();
                    piece_chars.extend(piece.bytes().map(|b| self.byte_chars[b as usize]));
                    self.encode_word(&piece_chars, &mut ids);
                }
            }
        }
        ids
    }

    /// `[SOT, ids..., EOT]` truncated to `context_length` (the last kept id replaced by EOT when truncated, as
    /// open_clip does), padded with 0 to `context_length`.
    pub fn tokenize(&self, text: &str, context_length: usize) -> Vec<u32> {
        let mut tokens = Vec::with_capacity(context_length.max(2));
        tokens.push(self.start_of_text);
        tokens.extend(self.encode(text));
        tokens.push(self.end_of_text);
        if tokens.len() > context_length {
            tokens.truncate(context_length);
            if let Some(last) = tokens.last_mut() {
                *last = self.end_of_text;
            }
        }
        tokens.resize(context_length, 0);
        tokens
    }

    fn encode_word(&self, word: &str, ids: &mut Vec<u32>) {
        let cache = || self.cache.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        if let Some(cached) = cache().get(word) {
            ids.extend_from_slice(cached);
            return;
        }
        // Every symbol is a byte character (with or without </w>) or a merge's result, all in the vocabulary.
        let word_ids: Vec<u32> =
            self.bpe(word).iter().filter_map(|symbol| self.encoder.get(symbol.as_str()).copied()).collect();
        ids.extend_from_slice(&word_ids);
        let mut cache = cache();
        if cache.len() >= MAX_CACHED_WORDS {
            cache.clear();
        }
        cache.insert(word.to_owned(), word_ids);
    }

    fn bpe(&self, word: &str) -> Vec<String> {
        let mut symbols: Vec<String> = word.chars().map(String::from).collect();
        if let Some(last) = symbols.last_mut() {
            last.push_str(END_OF_WORD);
        }
        // One key reused for every lookup: the map is keyed by owned pairs, and building one per pair would
        // allocate twice per lookup.
        let mut key = (String::new(), String::new());
        loop {
            let mut best: Option<(u32, usize)> = None;
            for (index, pair) in symbols.windows(2).enumerate() {
                key.0.clear();
                key.0.push_str(&pair[0]);
                key.1.clear();
                key.1.push_str(&pair[1]);
                if let Some(&rank) = self.merge_ranks.get(&key)
                    && best.is_none_or(|(best_rank, _)| rank < best_rank)
                {
                    best = Some((rank, index));
                }
            }
            let Some((_, first_index)) = best else { break };
            let (first, second) = (symbols[first_index].clone(), symbols[first_index + 1].clone());
            let mut merged = Vec::with_capacity(symbols.len() - 1);
            let mut rest = symbols.into_iter().peekable();
            while let Some(symbol) = rest.next() {
                if symbol == first && rest.peek() == Some(&second) {
                    rest.next();
                    merged.push(format!("{first}{second}"));
                } else {
                    merged.push(symbol);
                }
            }
            symbols = merged;
            if symbols.len() == 1 {
                break;
            }
        }
        symbols
    }
}

/// The printable byte values, which stand for themselves, in the order upstream lists them.
fn is_printable_byte(b: u8) -> bool {
    matches!(b, b'!'..=b'~' | 0xA1..=0xAC | 0xAE..=0xFF)
}

/// Byte values in upstream's `bytes_to_unicode` order: the printable ones, then the rest; the vocabulary starts
/// with the byte characters in this order, not by byte value.
fn byte_order() -> Vec<u8> {
    let printable = (0..=255u8).filter(|&b| is_printable_byte(b));
    printable.chain((0..=255u8).filter(|&b| !is_printable_byte(b))).collect()
}

/// Maps every byte to a printable character, so that BPE never sees whitespace or control characters: printable
/// bytes map to themselves, the others to U+0100 onwards in byte order.
fn bytes_to_unicode() -> [char; 256] {
    let mut table = ['\0'; 256];
    let mut next_unprintable = 256u32;
    for b in 0..=255u8 {
        table[b as usize] = if is_printable_byte(b) {
            char::from(b)
        } else {
            next_unprintable += 1;
            char::from_u32(next_unprintable - 1).unwrap_or(char::REPLACEMENT_CHARACTER)
        };
    }
    table
}

/// Python's `str.isspace`, which `str.split()` and `str.strip()` use: Unicode White_Space plus the four
/// information separators U+001C..U+001F.
fn is_python_space(c: char) -> bool {
    c.is_whitespace() || ('\u{1c}'..='\u{1f}').contains(&c)
}

/// `\p{L}` approximated by `char::is_alphabetic` (the Alphabetic property) minus `is_numeric`: that removes the
/// letter-numbers (Nl, e.g. Ⅻ) which are Alphabetic but not L, but keeps the combining vowel signs of Indic and
/// other scripts (Other_Alphabetic, Mn/Mc), which upstream splits off as punctuation-like pieces. std has no
/// general-category table; the difference only affects such scripts.
fn is_letter(c: char) -> bool {
    c.is_alphabetic() && !c.is_numeric()
}

/// `\p{N}`: `char::is_numeric` is exactly Nd, Nl and No.
fn is_number(c: char) -> bool {
    c.is_numeric()
}

/// The pieces of the pre-tokenization regex, in order.
struct PreTokens<'a> {
    rest: &'a str,
}

impl<'a> PreTokens<'a> {
    fn new(text: &'a str) -> Self {
        Self { rest: text }
    }

    /// The length of a contraction at the start of `text`; the regex is case-insensitive, and simple case folding
    /// also takes the long s (ſ) for s.
    fn contraction_len(text: &str) -> Option<usize> {
        let after = text.strip_prefix('\'')?;
        let mut chars = after.chars();
        let first = chars.next()?.to_ascii_lowercase();
        let second = chars.next().map(|c| c.to_ascii_lowercase());
        let tail = match (first, second) {
            ('s' | 't' | 'm' | 'd', _) => first.len_utf8(),
            ('ſ', _) => 'ſ'.len_utf8(),
            ('r' | 'v', Some('e')) | ('l', Some('l')) => 2,
            _ => return None,
        };
        Some(1 + tail)
    }
}

impl<'a> Iterator for PreTokens<'a> {
    type Item = &'a str;

    fn next(&mut self) -> Option<&'a str> {
        loop {
            let text = self.rest;
            let first = text.chars().next()?;
            let len = if text.starts_with(START_OF_TEXT) {
                START_OF_TEXT.len()
            } else if text.starts_with(END_OF_TEXT) {
                END_OF_TEXT.len()
            } else if let Some(len) = Self::contraction_len(text) {
                len
            } else if is_letter(first) {
                text.find(|c: char| !is_letter(c)).unwrap_or(text.len())
            } else if is_number(first) {
                first.len_utf8()
            } else if !first.is_whitespace() {
                text.find(|c: char| c.is_whitespace() || is_letter(c) || is_number(c)).unwrap_or(text.len())
            } else {
                self.rest = &text[first.len_utf8()..];
                continue;
            };
            self.rest = &text[len..];
            return Some(&text[..len]);
        }
    }
}

/// Upstream's `whitespace_clean(basic_clean(text)).lower()`, with the parts of ftfy listed in the module doc.
fn clean_text(text: &str) -> String {
    let mut fixed = String::with_capacity(text.len());
    for line in text.split_inclusive('\n') {
        // ftfy decodes entities only where the text does not look like HTML markup, judged line by line.
        let line = if line.contains('<') { line.to_owned() } else { html_unescape(line, EntityRules::Ftfy) };
        fix_characters(&line, &mut fixed);
    }
    let fixed = compose_accents(&fixed);
    let unescaped = html_unescape(&html_unescape(&fixed, EntityRules::Html), EntityRules::Html);
    let mut collapsed = String::with_capacity(unescaped.len());
    for word in unescaped.split(is_python_space).filter(|word| !word.is_empty()) {
        if !collapsed.is_empty() {
            collapsed.push(' ');
        }
        collapsed.push_str(word);
    }
    collapsed.to_lowercase()
}

/// The part of ftfy's NFC normalization that typed text needs: a Latin, Greek or Cyrillic letter followed by
/// combining accents (as macOS file names and some keyboards produce, "e\u{301}") takes them into the precomposed
/// letter, one after the other, until one does not compose; the marks after that one stay, as NFC keeps them
/// when they share its combining class (all the common accents above do). Accents needing canonical reordering
/// first (one below after one above) are left uncomposed.
fn compose_accents(text: &str) -> String {
    let is_mark = |c: char| ('\u{300}'..='\u{36f}').contains(&c);
    if !text.chars().any(is_mark) {
        return text.to_owned();
    }
    let mut out = String::with_capacity(text.len());
    let mut starter: Option<char> = None;
    for c in text.chars() {
        if let Some(letter) = starter.filter(|_| is_mark(c)) {
            let key = (letter as u32, c as u32);
            if let Ok(index) = COMPOSITIONS.binary_search_by(|&(l, m, _)| (l, m).cmp(&key)) {
                starter = char::from_u32(COMPOSITIONS[index].2);
                continue;
            }
        }
        out.extend(starter.take());
        if is_mark(c) {
            out.push(c);
        } else {
            starter = Some(c);
        }
    }
    out.extend(starter);
    out
}

/// ftfy's character fixes: C1 controls as Windows-1252, ligatures, character width, quotes, control characters.
fn fix_characters(text: &str, out: &mut String) {
    for c in text.chars() {
        match c {
            '\u{80}'..='\u{9f}' => out.push(WINDOWS_1252_C1[c as usize - 0x80]),
            '\u{0}'..='\u{8}' | '\u{b}' | '\u{e}'..='\u{1f}' | '\u{7f}' => {}
            '\u{206a}'..='\u{206f}' | '\u{feff}' | '\u{fff9}'..='\u{fffc}' => {}
            '\u{2bc}' | '\u{2018}'..='\u{201b}' => out.push('\''),
            '\u{201c}'..='\u{201f}' => out.push('"'),
            '\u{3000}' => out.push(' '),
            '\u{ff01}'..='\u{ff5e}' => out.push(char::from_u32(c as u32 - 0xfee0).unwrap_or(c)),
            '\u{ffe0}' => out.push('¢'),
            '\u{ffe1}' => out.push('£'),
            '\u{ffe2}' => out.push('¬'),
            '\u{ffe3}' => out.push_str(" \u{304}"),
            '\u{ffe4}' => out.push('¦'),
            '\u{ffe5}' => out.push('¥'),
            '\u{ffe6}' => out.push('₩'),
            _ => match LIGATURES.iter().find(|(ligature, _)| *ligature == c) {
                Some((_, letters)) => out.push_str(letters),
                None => out.push(c),
            },
        }
    }
}

const LIGATURES: [(char, &str); 22] = [
    ('Ĳ', "IJ"),
    ('ĳ', "ij"),
    ('ŉ', "ʼn"),
    ('Ǳ', "DZ"),
    ('ǲ', "Dz"),
    ('ǳ', "dz"),
    ('Ǆ', "DŽ"),
    ('ǅ', "Dž"),
    ('ǆ', "dž"),
    ('Ǉ', "LJ"),
    ('ǈ', "Lj"),
    ('ǉ', "lj"),
    ('Ǌ', "NJ"),
    ('ǋ', "Nj"),
    ('ǌ', "nj"),
    ('ﬀ', "ff"),
    ('ﬁ', "fi"),
    ('ﬂ', "fl"),
    ('ﬃ', "ffi"),
    ('ﬄ', "ffl"),
    ('ﬅ', "ſt"),
    ('ﬆ', "st"),
];

#[derive(Clone, Copy, PartialEq)]
enum EntityRules {
    /// Python's `html.unescape`: semicolons optional for numbers and legacy names, a legacy name may prefix
    /// other letters ("&notit;" → "¬it;").
    Html,
    /// ftfy's `unescape_html`: only `&name;` / `&#...;` of at most 24 letters and digits, exact names.
    Ftfy,
}

fn html_unescape(text: &str, rules: EntityRules) -> String {
    let mut out = String::with_capacity(text.len());
    let mut rest = text;
    while let Some(amp) = rest.find('&') {
        out.push_str(&rest[..amp]);
        let reference = &rest[amp + 1..];
        let decoded = match rules {
            EntityRules::Html => decode_html_reference(reference, &mut out),
            EntityRules::Ftfy => decode_ftfy_reference(reference, &mut out),
        };
        match decoded {
            Some(consumed) => rest = &reference[consumed..],
            None => {
                out.push('&');
                rest = reference;
            }
        }
    }
    out.push_str(rest);
    out
}

/// Decodes the reference after an '&' into `out`; returns the bytes it used, or None to keep the '&'.
fn decode_html_reference(reference: &str, out: &mut String) -> Option<usize> {
    if let Some(number) = reference.strip_prefix('#') {
        let (digits_start, radix) = match number.as_bytes().first() {
            Some(b'x' | b'X') => (1, 16),
            _ => (0, 10),
        };
        let digits = &number[digits_start..];
        let digits_len = digits.find(|c: char| !c.is_digit(radix)).unwrap_or(digits.len());
        if digits_len == 0 {
            return None;
        }
        let semicolon = usize::from(digits[digits_len..].starts_with(';'));
        push_code_point(parse_saturating(&digits[..digits_len], radix), out);
        return Some(1 + digits_start + digits_len + semicolon);
    }
    let name_len = reference
        .char_indices()
        .take_while(|&(_, c)| !matches!(c, '\t' | '\n' | '\u{c}' | ' ' | '<' | '&' | '#' | ';'))
        .take(32)
        .last()
        .map_or(0, |(index, c)| index + c.len_utf8());
    if name_len == 0 {
        return None;
    }
    let name = &reference[..name_len];
    if reference[name_len..].starts_with(';')
        && let Some((_, text, _)) = named_entity(name)
    {
        out.push_str(text);
        return Some(name_len + 1);
    }
    // The longest legacy name (at least two letters) that starts the reference, as html.unescape does.
    let prefix_ends = name.char_indices().map(|(index, _)| index).skip(2).chain([name_len]);
    let prefix_ends: Vec<usize> = prefix_ends.collect();
    for &end in prefix_ends.iter().rev() {
        if let Some((_, text, true)) = named_entity(&name[..end]) {
            out.push_str(text);
            return Some(end);
        }
    }
    None
}

fn decode_ftfy_reference(reference: &str, out: &mut String) -> Option<usize> {
    let body = reference.strip_prefix('#').unwrap_or(reference);
    let hash = reference.len() - body.len();
    let body_len = body.find(|c: char| !c.is_ascii_alphanumeric()).unwrap_or(body.len());
    if body_len == 0 || body_len > 24 || !body[body_len..].starts_with(';') {
        return None;
    }
    let consumed = hash + body_len + 1;
    if hash == 1 {
        // ftfy hands numeric references to html.unescape and keeps them unless it used the semicolon.
        let mut decoded = String::new();
        return (decode_html_reference(reference, &mut decoded) == Some(consumed)).then(|| {
            out.push_str(&decoded);
            consumed
        });
    }
    let (_, text, _) = named_entity(&body[..body_len])?;
    out.push_str(text);
    Some(consumed)
}

fn parse_saturating(digits: &str, radix: u32) -> u32 {
    digits
        .chars()
        .fold(0u32, |value, digit| value.saturating_mul(radix).saturating_add(digit.to_digit(radix).unwrap_or(0)))
}

/// What html.unescape makes of `&#number;`.
fn push_code_point(number: u32, out: &mut String) {
    match number {
        0 => out.push(char::REPLACEMENT_CHARACTER),
        0x0d => out.push('\r'),
        0x80..=0x9f => out.push(WINDOWS_1252_C1[number as usize - 0x80]),
        0x01..=0x08 | 0x0b | 0x0e..=0x1f | 0x7f | 0xfdd0..=0xfdef => {}
        _ if number & 0xfffe == 0xfffe && number <= 0x10ffff => {}
        _ => out.push(char::from_u32(number).unwrap_or(char::REPLACEMENT_CHARACTER)),
    }
}

fn named_entity(name: &str) -> Option<(&'static str, &'static str, bool)> {
    NAMED_ENTITIES.binary_search_by(|(entry, _, _)| (*entry).cmp(name)).ok().map(|index| NAMED_ENTITIES[index])
}

/// Named entities: (name, text, whether HTML also accepts it without the semicolon), sorted by name for binary search.
const NAMED_ENTITIES: [(&str, &str, bool); 211] = [
    ("AElig", "\u{c6}", true),
    ("AMP", "&", true),
    ("Aacute", "\u{c1}", true),
    ("Acirc", "\u{c2}", true),
    ("Agrave", "\u{c0}", true),
    ("Alpha", "\u{391}", false),
    ("Aring", "\u{c5}", true),
    ("Atilde", "\u{c3}", true),
    ("Auml", "\u{c4}", true),
    ("Beta", "\u{392}", false),
    ("COPY", "\u{a9}", true),
    ("Ccedil", "\u{c7}", true),
    ("Dagger", "\u{2021}", false),
    ("Delta", "\u{394}", false),
    ("ETH", "\u{d0}", true),
    ("Eacute", "\u{c9}", true),
    ("Ecirc", "\u{ca}", true),
    ("Egrave", "\u{c8}", true),
    ("Euml", "\u{cb}", true),
    ("GT", ">", true),
    ("Gamma", "\u{393}", false),
    ("Iacute", "\u{cd}", true),
    ("Icirc", "\u{ce}", true),
    ("Igrave", "\u{cc}", true),
    ("Iuml", "\u{cf}", true),
    ("LT", "<", true),
    ("Lambda", "\u{39b}", false),
    ("Ntilde", "\u{d1}", true),
    ("OElig", "\u{152}", false),
    ("Oacute", "\u{d3}", true),
    ("Ocirc", "\u{d4}", true),
    ("Ograve", "\u{d2}", true),
    ("Omega", "\u{3a9}", false),
    ("Oslash", "\u{d8}", true),
    ("Otilde", "\u{d5}", true),
    ("Ouml", "\u{d6}", true),
    ("Phi", "\u{3a6}", false),
    ("Pi", "\u{3a0}", false),
    ("Prime", "\u{2033}", false),
    ("Psi", "\u{3a8}", false),
    ("QUOT", "\u{22}", true),
    ("REG", "\u{ae}", true),
    ("Scaron", "\u{160}", false),
    ("Sigma", "\u{3a3}", false),
    ("THORN", "\u{de}", true),
    ("Theta", "\u{398}", false),
    ("Uacute", "\u{da}", true),
    ("Ucirc", "\u{db}", true),
    ("Ugrave", "\u{d9}", true),
    ("Uuml", "\u{dc}", true),
    ("Yacute", "\u{dd}", true),
    ("Yuml", "\u{178}", false),
    ("aacute", "\u{e1}", true),
    ("acirc", "\u{e2}", true),
    ("acute", "\u{b4}", true),
    ("aelig", "\u{e6}", true),
    ("agrave", "\u{e0}", true),
    ("alpha", "\u{3b1}", false),
    ("amp", "&", true),
    ("and", "\u{2227}", false),
    ("apos", "'", false),
    ("aring", "\u{e5}", true),
    ("asymp", "\u{2248}", false),
    ("atilde", "\u{e3}", true),
    ("auml", "\u{e4}", true),
    ("bdquo", "\u{201e}", false),
    ("beta", "\u{3b2}", false),
    ("brvbar", "\u{a6}", true),
    ("bull", "\u{2022}", false),
    ("cap", "\u{2229}", false),
    ("ccedil", "\u{e7}", true),
    ("cedil", "\u{b8}", true),
    ("cent", "\u{a2}", true),
    ("check", "\u{2713}", false),
    ("chi", "\u{3c7}", false),
    ("circ", "\u{2c6}", false),
    ("clubs", "\u{2663}", false),
    ("copy", "\u{a9}", true),
    ("cross", "\u{2717}", false),
    ("cup", "\u{222a}", false),
    ("curren", "\u{a4}", true),
    ("dagger", "\u{2020}", false),
    ("darr", "\u{2193}", false),
    ("deg", "\u{b0}", true),
    ("delta", "\u{3b4}", false),
    ("diams", "\u{2666}", false),
    ("divide", "\u{f7}", true),
    ("eacute", "\u{e9}", true),
    ("ecirc", "\u{ea}", true),
    ("egrave", "\u{e8}", true),
    ("emsp", "\u{2003}", false),
    ("ensp", "\u{2002}", false),
    ("epsilon", "\u{3b5}", false),
    ("equiv", "\u{2261}", false),
    ("eta", "\u{3b7}", false),
    ("eth", "\u{f0}", true),
    ("euml", "\u{eb}", true),
    ("euro", "\u{20ac}", false),
    ("fnof", "\u{192}", false),
    ("frac12", "\u{bd}", true),
    ("frac14", "\u{bc}", true),
    ("frac34", "\u{be}", true),
    ("gamma", "\u{3b3}", false),
    ("ge", "\u{2265}", false),
    ("gt", ">", true),
    ("harr", "\u{2194}", false),
    ("hearts", "\u{2665}", false),
    ("hellip", "\u{2026}", false),
    ("iacute", "\u{ed}", true),
    ("icirc", "\u{ee}", true),
    ("iexcl", "\u{a1}", true),
    ("igrave", "\u{ec}", true),
    ("infin", "\u{221e}", false),
    ("int", "\u{222b}", false),
    ("iota", "\u{3b9}", false),
    ("iquest", "\u{bf}", true),
    ("isin", "\u{2208}", false),
    ("iuml", "\u{ef}", true),
    ("kappa", "\u{3ba}", false),
    ("lambda", "\u{3bb}", false),
    ("laquo", "\u{ab}", true),
    ("larr", "\u{2190}", false),
    ("ldquo", "\u{201c}", false),
    ("le", "\u{2264}", false),
    ("lrm", "\u{200e}", false),
    ("lsaquo", "\u{2039}", false),
    ("lsquo", "\u{2018}", false),
    ("lt", "<", true),
    ("macr", "\u{af}", true),
    ("mdash", "\u{2014}", false),
    ("micro", "\u{b5}", true),
    ("middot", "\u{b7}", true),
    ("minus", "\u{2212}", false),
    ("mu", "\u{3bc}", false),
    ("nabla", "\u{2207}", false),
    ("nbsp", "\u{a0}", true),
    ("ndash", "\u{2013}", false),
    ("ne", "\u{2260}", false),
    ("not", "\u{ac}", true),
    ("notin", "\u{2209}", false),
    ("ntilde", "\u{f1}", true),
    ("nu", "\u{3bd}", false),
    ("oacute", "\u{f3}", true),
    ("ocirc", "\u{f4}", true),
    ("oelig", "\u{153}", false),
    ("ograve", "\u{f2}", true),
    ("omega", "\u{3c9}", false),
    ("omicron", "\u{3bf}", false),
    ("or", "\u{2228}", false),
    ("ordf", "\u{aa}", true),
    ("ordm", "\u{ba}", true),
    ("oslash", "\u{f8}", true),
    ("otilde", "\u{f5}", true),
    ("ouml", "\u{f6}", true),
    ("para", "\u{b6}", true),
    ("part", "\u{2202}", false),
    ("permil", "\u{2030}", false),
    ("phi", "\u{3c6}", false),
    ("pi", "\u{3c0}", false),
    ("plusmn", "\u{b1}", true),
    ("pound", "\u{a3}", true),
    ("prime", "\u{2032}", false),
    ("prod", "\u{220f}", false),
    ("psi", "\u{3c8}", false),
    ("quot", "\u{22}", true),
    ("radic", "\u{221a}", false),
    ("raquo", "\u{bb}", true),
    ("rarr", "\u{2192}", false),
    ("rdquo", "\u{201d}", false),
    ("reg", "\u{ae}", true),
    ("rho", "\u{3c1}", false),
    ("rlm", "\u{200f}", false),
    ("rsaquo", "\u{203a}", false),
    ("rsquo", "\u{2019}", false),
    ("sbquo", "\u{201a}", false),
    ("scaron", "\u{161}", false),
    ("sect", "\u{a7}", true),
    ("shy", "\u{ad}", true),
    ("sigma", "\u{3c3}", false),
    ("sigmaf", "\u{3c2}", false),
    ("sim", "\u{223c}", false),
    ("spades", "\u{2660}", false),
    ("star", "\u{2606}", false),
    ("starf", "\u{2605}", false),
    ("sum", "\u{2211}", false),
    ("sup1", "\u{b9}", true),
    ("sup2", "\u{b2}", true),
    ("sup3", "\u{b3}", true),
    ("szlig", "\u{df}", true),
    ("tau", "\u{3c4}", false),
    ("there4", "\u{2234}", false),
    ("theta", "\u{3b8}", false),
    ("thinsp", "\u{2009}", false),
    ("thorn", "\u{fe}", true),
    ("tilde", "\u{2dc}", false),
    ("times", "\u{d7}", true),
    ("trade", "\u{2122}", false),
    ("uacute", "\u{fa}", true),
    ("uarr", "\u{2191}", false),
    ("ucirc", "\u{fb}", true),
    ("ugrave", "\u{f9}", true),
    ("uml", "\u{a8}", true),
    ("upsilon", "\u{3c5}", false),
    ("uuml", "\u{fc}", true),
    ("xi", "\u{3be}", false),
    ("yacute", "\u{fd}", true),
    ("yen", "\u{a5}", true),
    ("yuml", "\u{ff}", true),
    ("zeta", "\u{3b6}", false),
    ("zwj", "\u{200d}", false),
    ("zwnj", "\u{200c}", false),
];

/// What HTML makes of the C1 references &#128; to &#159; (Windows-1252), as html.unescape does.
const WINDOWS_1252_C1: [char; 32] = [
    '\u{20ac}', '\u{81}', '\u{201a}', '\u{192}', '\u{201e}', '\u{2026}', '\u{2020}', '\u{2021}', '\u{2c6}', '\u{2030}',
    '\u{160}', '\u{2039}', '\u{152}', '\u{8d}', '\u{17d}', '\u{8f}', '\u{90}', '\u{2018}', '\u{2019}', '\u{201c}',
    '\u{201d}', '\u{2022}', '\u{2013}', '\u{2014}', '\u{2dc}', '\u{2122}', '\u{161}', '\u{203a}', '\u{153}', '\u{9d}',
    '\u{17e}', '\u{178}',
];

/// Canonical compositions of a letter and one combining mark (U+0300..U+036F) for Latin, Greek and Cyrillic,
/// `(letter, mark, composed)`, sorted for binary search; generated from Python's unicodedata.
#[rustfmt::skip]
const COMPOSITIONS: [(u32, u32, u32); 572] = [
    (0x41, 0x300, 0xC0), (0x41, 0x301, 0xC1), (0x41, 0x302, 0xC2), (0x41, 0x303, 0xC3), (0x41, 0x304, 0x100),
    (0x41, 0x306, 0x102), (0x41, 0x307, 0x226), (0x41, 0x308, 0xC4), (0x41, 0x309, 0x1EA2), (0x41, 0x30A, 0xC5),
    (0x41, 0x30C, 0x1CD), (0x41, 0x30F, 0x200), (0x41, 0x311, 0x202), (0x41, 0x323, 0x1EA0), (0x41, 0x325, 0x1E00),
    (0x41, 0x328, 0x104), (0x42, 0x307, 0x1E02), (0x42, 0x323, 0x1E04), (0x42, 0x331, 0x1E06), (0x43, 0x301, 0x106),
    (0x43, 0x302, 0x108), (0x43, 0x307, 0x10A), (0x43, 0x30C, 0x10C), (0x43, 0x327, 0xC7), (0x44, 0x307, 0x1E0A),
    (0x44, 0x30C, 0x10E), (0x44, 0x323, 0x1E0C), (0x44, 0x327, 0x1E10), (0x44, 0x32D, 0x1E12), (0x44, 0x331, 0x1E0E),
    (0x45, 0x300, 0xC8), (0x45, 0x301, 0xC9), (0x45, 0x302, 0xCA), (0x45, 0x303, 0x1EBC), (0x45, 0x304, 0x112),
    (0x45, 0x306, 0x114), (0x45, 0x307, 0x116), (0x45, 0x308, 0xCB), (0x45, 0x309, 0x1EBA), (0x45, 0x30C, 0x11A),
    (0x45, 0x30F, 0x204), (0x45, 0x311, 0x206), (0x45, 0x323, 0x1EB8), (0x45, 0x327, 0x228), (0x45, 0x328, 0x118),
    (0x45, 0x32D, 0x1E18), (0x45, 0x330, 0x1E1A), (0x46, 0x307, 0x1E1E), (0x47, 0x301, 0x1F4), (0x47, 0x302, 0x11C),
    (0x47, 0x304, 0x1E20), (0x47, 0x306, 0x11E), (0x47, 0x307, 0x120), (0x47, 0x30C, 0x1E6), (0x47, 0x327, 0x122),
    (0x48, 0x302, 0x124), (0x48, 0x307, 0x1E22), (0x48, 0x308, 0x1E26), (0x48, 0x30C, 0x21E), (0x48, 0x323, 0x1E24),
    (0x48, 0x327, 0x1E28), (0x48, 0x32E, 0x1E2A), (0x49, 0x300, 0xCC), (0x49, 0x301, 0xCD), (0x49, 0x302, 0xCE),
    (0x49, 0x303, 0x128), (0x49, 0x304, 0x12A), (0x49, 0x306, 0x12C), (0x49, 0x307, 0x130), (0x49, 0x308, 0xCF),
    (0x49, 0x309, 0x1EC8), (0x49, 0x30C, 0x1CF), (0x49, 0x30F, 0x208), (0x49, 0x311, 0x20A), (0x49, 0x323, 0x1ECA),
    (0x49, 0x328, 0x12E), (0x49, 0x330, 0x1E2C), (0x4A, 0x302, 0x134), (0x4B, 0x301, 0x1E30), (0x4B, 0x30C, 0x1E8),
    (0x4B, 0x323, 0x1E32), (0x4B, 0x327, 0x136), (0x4B, 0x331, 0x1E34), (0x4C, 0x301, 0x139), (0x4C, 0x30C, 0x13D),
    (0x4C, 0x323, 0x1E36), (0x4C, 0x327, 0x13B), (0x4C, 0x32D, 0x1E3C), (0x4C, 0x331, 0x1E3A), (0x4D, 0x301, 0x1E3E),
    (0x4D, 0x307, 0x1E40), (0x4D, 0x323, 0x1E42), (0x4E, 0x300, 0x1F8), (0x4E, 0x301, 0x143), (0x4E, 0x303, 0xD1),
    (0x4E, 0x307, 0x1E44), (0x4E, 0x30C, 0x147), (0x4E, 0x323, 0x1E46), (0x4E, 0x327, 0x145), (0x4E, 0x32D, 0x1E4A),
    (0x4E, 0x331, 0x1E48), (0x4F, 0x300, 0xD2), (0x4F, 0x301, 0xD3), (0x4F, 0x302, 0xD4), (0x4F, 0x303, 0xD5),
    (0x4F, 0x304, 0x14C), (0x4F, 0x306, 0x14E), (0x4F, 0x307, 0x22E), (0x4F, 0x308, 0xD6), (0x4F, 0x309, 0x1ECE),
    (0x4F, 0x30B, 0x150), (0x4F, 0x30C, 0x1D1), (0x4F, 0x30F, 0x20C), (0x4F, 0x311, 0x20E), (0x4F, 0x31B, 0x1A0),
    (0x4F, 0x323, 0x1ECC), (0x4F, 0x328, 0x1EA), (0x50, 0x301, 0x1E54), (0x50, 0x307, 0x1E56), (0x52, 0x301, 0x154),
    (0x52, 0x307, 0x1E58), (0x52, 0x30C, 0x158), (0x52, 0x30F, 0x210), (0x52, 0x311, 0x212), (0x52, 0x323, 0x1E5A),
    (0x52, 0x327, 0x156), (0x52, 0x331, 0x1E5E), (0x53, 0x301, 0x15A), (0x53, 0x302, 0x15C), (0x53, 0x307, 0x1E60),
    (0x53, 0x30C, 0x160), (0x53, 0x323, 0x1E62), (0x53, 0x326, 0x218), (0x53, 0x327, 0x15E), (0x54, 0x307, 0x1E6A),
    (0x54, 0x30C, 0x164), (0x54, 0x323, 0x1E6C), (0x54, 0x326, 0x21A), (0x54, 0x327, 0x162), (0x54, 0x32D, 0x1E70),
    (0x54, 0x331, 0x1E6E), (0x55, 0x300, 0xD9), (0x55, 0x301, 0xDA), (0x55, 0x302, 0xDB), (0x55, 0x303, 0x168),
    (0x55, 0x304, 0x16A), (0x55, 0x306, 0x16C), (0x55, 0x308, 0xDC), (0x55, 0x309, 0x1EE6), (0x55, 0x30A, 0x16E),
    (0x55, 0x30B, 0x170), (0x55, 0x30C, 0x1D3), (0x55, 0x30F, 0x214), (0x55, 0x311, 0x216), (0x55, 0x31B, 0x1AF),
    (0x55, 0x323, 0x1EE4), (0x55, 0x324, 0x1E72), (0x55, 0x328, 0x172), (0x55, 0x32D, 0x1E76), (0x55, 0x330, 0x1E74),
    (0x56, 0x303, 0x1E7C), (0x56, 0x323, 0x1E7E), (0x57, 0x300, 0x1E80), (0x57, 0x301, 0x1E82), (0x57, 0x302, 0x174),
    (0x57, 0x307, 0x1E86), (0x57, 0x308, 0x1E84), (0x57, 0x323, 0x1E88), (0x58, 0x307, 0x1E8A), (0x58, 0x308, 0x1E8C),
    (0x59, 0x300, 0x1EF2), (0x59, 0x301, 0xDD), (0x59, 0x302, 0x176), (0x59, 0x303, 0x1EF8), (0x59, 0x304, 0x232),
    (0x59, 0x307, 0x1E8E), (0x59, 0x308, 0x178), (0x59, 0x309, 0x1EF6), (0x59, 0x323, 0x1EF4), (0x5A, 0x301, 0x179),
    (0x5A, 0x302, 0x1E90), (0x5A, 0x307, 0x17B), (0x5A, 0x30C, 0x17D), (0x5A, 0x323, 0x1E92), (0x5A, 0x331, 0x1E94),
    (0x61, 0x300, 0xE0), (0x61, 0x301, 0xE1), (0x61, 0x302, 0xE2), (0x61, 0x303, 0xE3), (0x61, 0x304, 0x101),
    (0x61, 0x306, 0x103), (0x61, 0x307, 0x227), (0x61, 0x308, 0xE4), (0x61, 0x309, 0x1EA3), (0x61, 0x30A, 0xE5),
    (0x61, 0x30C, 0x1CE), (0x61, 0x30F, 0x201), (0x61, 0x311, 0x203), (0x61, 0x323, 0x1EA1), (0x61, 0x325, 0x1E01),
    (0x61, 0x328, 0x105), (0x62, 0x307, 0x1E03), (0x62, 0x323, 0x1E05), (0x62, 0x331, 0x1E07), (0x63, 0x301, 0x107),
    (0x63, 0x302, 0x109), (0x63, 0x307, 0x10B), (0x63, 0x30C, 0x10D), (0x63, 0x327, 0xE7), (0x64, 0x307, 0x1E0B),
    (0x64, 0x30C, 0x10F), (0x64, 0x323, 0x1E0D), (0x64, 0x327, 0x1E11), (0x64, 0x32D, 0x1E13), (0x64, 0x331, 0x1E0F),
    (0x65, 0x300, 0xE8), (0x65, 0x301, 0xE9), (0x65, 0x302, 0xEA), (0x65, 0x303, 0x1EBD), (0x65, 0x304, 0x113),
    (0x65, 0x306, 0x115), (0x65, 0x307, 0x117), (0x65, 0x308, 0xEB), (0x65, 0x309, 0x1EBB), (0x65, 0x30C, 0x11B),
    (0x65, 0x30F, 0x205), (0x65, 0x311, 0x207), (0x65, 0x323, 0x1EB9), (0x65, 0x327, 0x229), (0x65, 0x328, 0x119),
    (0x65, 0x32D, 0x1E19), (0x65, 0x330, 0x1E1B), (0x66, 0x307, 0x1E1F), (0x67, 0x301, 0x1F5), (0x67, 0x302, 0x11D),
    (0x67, 0x304, 0x1E21), (0x67, 0x306, 0x11F), (0x67, 0x307, 0x121), (0x67, 0x30C, 0x1E7), (0x67, 0x327, 0x123),
    (0x68, 0x302, 0x125), (0x68, 0x307, 0x1E23), (0x68, 0x308, 0x1E27), (0x68, 0x30C, 0x21F), (0x68, 0x323, 0x1E25),
    (0x68, 0x327, 0x1E29), (0x68, 0x32E, 0x1E2B), (0x68, 0x331, 0x1E96), (0x69, 0x300, 0xEC), (0x69, 0x301, 0xED),
    (0x69, 0x302, 0xEE), (0x69, 0x303, 0x129), (0x69, 0x304, 0x12B), (0x69, 0x306, 0x12D), (0x69, 0x308, 0xEF),
    (0x69, 0x309, 0x1EC9), (0x69, 0x30C, 0x1D0), (0x69, 0x30F, 0x209), (0x69, 0x311, 0x20B), (0x69, 0x323, 0x1ECB),
    (0x69, 0x328, 0x12F), (0x69, 0x330, 0x1E2D), (0x6A, 0x302, 0x135), (0x6A, 0x30C, 0x1F0), (0x6B, 0x301, 0x1E31),
    (0x6B, 0x30C, 0x1E9), (0x6B, 0x323, 0x1E33), (0x6B, 0x327, 0x137), (0x6B, 0x331, 0x1E35), (0x6C, 0x301, 0x13A),
    (0x6C, 0x30C, 0x13E), (0x6C, 0x323, 0x1E37), (0x6C, 0x327, 0x13C), (0x6C, 0x32D, 0x1E3D), (0x6C, 0x331, 0x1E3B),
    (0x6D, 0x301, 0x1E3F), (0x6D, 0x307, 0x1E41), (0x6D, 0x323, 0x1E43), (0x6E, 0x300, 0x1F9), (0x6E, 0x301, 0x144),
    (0x6E, 0x303, 0xF1), (0x6E, 0x307, 0x1E45), (0x6E, 0x30C, 0x148), (0x6E, 0x323, 0x1E47), (0x6E, 0x327, 0x146),
    (0x6E, 0x32D, 0x1E4B), (0x6E, 0x331, 0x1E49), (0x6F, 0x300, 0xF2), (0x6F, 0x301, 0xF3), (0x6F, 0x302, 0xF4),
    (0x6F, 0x303, 0xF5), (0x6F, 0x304, 0x14D), (0x6F, 0x306, 0x14F), (0x6F, 0x307, 0x22F), (0x6F, 0x308, 0xF6),
    (0x6F, 0x309, 0x1ECF), (0x6F, 0x30B, 0x151), (0x6F, 0x30C, 0x1D2), (0x6F, 0x30F, 0x20D), (0x6F, 0x311, 0x20F),
    (0x6F, 0x31B, 0x1A1), (0x6F, 0x323, 0x1ECD), (0x6F, 0x328, 0x1EB), (0x70, 0x301, 0x1E55), (0x70, 0x307, 0x1E57),
    (0x72, 0x301, 0x155), (0x72, 0x307, 0x1E59), (0x72, 0x30C, 0x159), (0x72, 0x30F, 0x211), (0x72, 0x311, 0x213),
    (0x72, 0x323, 0x1E5B), (0x72, 0x327, 0x157), (0x72, 0x331, 0x1E5F), (0x73, 0x301, 0x15B), (0x73, 0x302, 0x15D),
    (0x73, 0x307, 0x1E61), (0x73, 0x30C, 0x161), (0x73, 0x323, 0x1E63), (0x73, 0x326, 0x219), (0x73, 0x327, 0x15F),
    (0x74, 0x307, 0x1E6B), (0x74, 0x308, 0x1E97), (0x74, 0x30C, 0x165), (0x74, 0x323, 0x1E6D), (0x74, 0x326, 0x21B),
    (0x74, 0x327, 0x163), (0x74, 0x32D, 0x1E71), (0x74, 0x331, 0x1E6F), (0x75, 0x300, 0xF9), (0x75, 0x301, 0xFA),
    (0x75, 0x302, 0xFB), (0x75, 0x303, 0x169), (0x75, 0x304, 0x16B), (0x75, 0x306, 0x16D), (0x75, 0x308, 0xFC),
    (0x75, 0x309, 0x1EE7), (0x75, 0x30A, 0x16F), (0x75, 0x30B, 0x171), (0x75, 0x30C, 0x1D4), (0x75, 0x30F, 0x215),
    (0x75, 0x311, 0x217), (0x75, 0x31B, 0x1B0), (0x75, 0x323, 0x1EE5), (0x75, 0x324, 0x1E73), (0x75, 0x328, 0x173),
    (0x75, 0x32D, 0x1E77), (0x75, 0x330, 0x1E75), (0x76, 0x303, 0x1E7D), (0x76, 0x323, 0x1E7F), (0x77, 0x300, 0x1E81),
    (0x77, 0x301, 0x1E83), (0x77, 0x302, 0x175), (0x77, 0x307, 0x1E87), (0x77, 0x308, 0x1E85), (0x77, 0x30A, 0x1E98),
    (0x77, 0x323, 0x1E89), (0x78, 0x307, 0x1E8B), (0x78, 0x308, 0x1E8D), (0x79, 0x300, 0x1EF3), (0x79, 0x301, 0xFD),
    (0x79, 0x302, 0x177), (0x79, 0x303, 0x1EF9), (0x79, 0x304, 0x233), (0x79, 0x307, 0x1E8F), (0x79, 0x308, 0xFF),
    (0x79, 0x309, 0x1EF7), (0x79, 0x30A, 0x1E99), (0x79, 0x323, 0x1EF5), (0x7A, 0x301, 0x17A), (0x7A, 0x302, 0x1E91),
    (0x7A, 0x307, 0x17C), (0x7A, 0x30C, 0x17E), (0x7A, 0x323, 0x1E93), (0x7A, 0x331, 0x1E95), (0xA8, 0x301, 0x385),
    (0xC2, 0x300, 0x1EA6), (0xC2, 0x301, 0x1EA4), (0xC2, 0x303, 0x1EAA), (0xC2, 0x309, 0x1EA8), (0xC4, 0x304, 0x1DE),
    (0xC5, 0x301, 0x1FA), (0xC6, 0x301, 0x1FC), (0xC6, 0x304, 0x1E2), (0xC7, 0x301, 0x1E08), (0xCA, 0x300, 0x1EC0),
    (0xCA, 0x301, 0x1EBE), (0xCA, 0x303, 0x1EC4), (0xCA, 0x309, 0x1EC2), (0xCF, 0x301, 0x1E2E), (0xD4, 0x300, 0x1ED2),
    (0xD4, 0x301, 0x1ED0), (0xD4, 0x303, 0x1ED6), (0xD4, 0x309, 0x1ED4), (0xD5, 0x301, 0x1E4C), (0xD5, 0x304, 0x22C),
    (0xD5, 0x308, 0x1E4E), (0xD6, 0x304, 0x22A), (0xD8, 0x301, 0x1FE), (0xDC, 0x300, 0x1DB), (0xDC, 0x301, 0x1D7),
    (0xDC, 0x304, 0x1D5), (0xDC, 0x30C, 0x1D9), (0xE2, 0x300, 0x1EA7), (0xE2, 0x301, 0x1EA5), (0xE2, 0x303, 0x1EAB),
    (0xE2, 0x309, 0x1EA9), (0xE4, 0x304, 0x1DF), (0xE5, 0x301, 0x1FB), (0xE6, 0x301, 0x1FD), (0xE6, 0x304, 0x1E3),
    (0xE7, 0x301, 0x1E09), (0xEA, 0x300, 0x1EC1), (0xEA, 0x301, 0x1EBF), (0xEA, 0x303, 0x1EC5), (0xEA, 0x309, 0x1EC3),
    (0xEF, 0x301, 0x1E2F), (0xF4, 0x300, 0x1ED3), (0xF4, 0x301, 0x1ED1), (0xF4, 0x303, 0x1ED7), (0xF4, 0x309, 0x1ED5),
    (0xF5, 0x301, 0x1E4D), (0xF5, 0x304, 0x22D), (0xF5, 0x308, 0x1E4F), (0xF6, 0x304, 0x22B), (0xF8, 0x301, 0x1FF),
    (0xFC, 0x300, 0x1DC), (0xFC, 0x301, 0x1D8), (0xFC, 0x304, 0x1D6), (0xFC, 0x30C, 0x1DA), (0x102, 0x300, 0x1EB0),
    (0x102, 0x301, 0x1EAE), (0x102, 0x303, 0x1EB4), (0x102, 0x309, 0x1EB2), (0x103, 0x300, 0x1EB1),
    (0x103, 0x301, 0x1EAF), (0x103, 0x303, 0x1EB5), (0x103, 0x309, 0x1EB3), (0x112, 0x300, 0x1E14),
    (0x112, 0x301, 0x1E16), (0x113, 0x300, 0x1E15), (0x113, 0x301, 0x1E17), (0x14C, 0x300, 0x1E50),
    (0x14C, 0x301, 0x1E52), (0x14D, 0x300, 0x1E51), (0x14D, 0x301, 0x1E53), (0x15A, 0x307, 0x1E64),
    (0x15B, 0x307, 0x1E65), (0x160, 0x307, 0x1E66), (0x161, 0x307, 0x1E67), (0x168, 0x301, 0x1E78),
    (0x169, 0x301, 0x1E79), (0x16A, 0x308, 0x1E7A), (0x16B, 0x308, 0x1E7B), (0x17F, 0x307, 0x1E9B),
    (0x1A0, 0x300, 0x1EDC), (0x1A0, 0x301, 0x1EDA), (0x1A0, 0x303, 0x1EE0), (0x1A0, 0x309, 0x1EDE),
    (0x1A0, 0x323, 0x1EE2), (0x1A1, 0x300, 0x1EDD), (0x1A1, 0x301, 0x1EDB), (0x1A1, 0x303, 0x1EE1),
    (0x1A1, 0x309, 0x1EDF), (0x1A1, 0x323, 0x1EE3), (0x1AF, 0x300, 0x1EEA), (0x1AF, 0x301, 0x1EE8),
    (0x1AF, 0x303, 0x1EEE), (0x1AF, 0x309, 0x1EEC), (0x1AF, 0x323, 0x1EF0), (0x1B0, 0x300, 0x1EEB),
    (0x1B0, 0x301, 0x1EE9), (0x1B0, 0x303, 0x1EEF), (0x1B0, 0x309, 0x1EED), (0x1B0, 0x323, 0x1EF1),
    (0x1B7, 0x30C, 0x1EE), (0x1EA, 0x304, 0x1EC), (0x1EB, 0x304, 0x1ED), (0x226, 0x304, 0x1E0), (0x227, 0x304, 0x1E1),
    (0x228, 0x306, 0x1E1C), (0x229, 0x306, 0x1E1D), (0x22E, 0x304, 0x230), (0x22F, 0x304, 0x231),
    (0x292, 0x30C, 0x1EF), (0x391, 0x301, 0x386), (0x395, 0x301, 0x388), (0x397, 0x301, 0x389), (0x399, 0x301, 0x38A),
    (0x399, 0x308, 0x3AA), (0x39F, 0x301, 0x38C), (0x3A5, 0x301, 0x38E), (0x3A5, 0x308, 0x3AB), (0x3A9, 0x301, 0x38F),
    (0x3B1, 0x301, 0x3AC), (0x3B5, 0x301, 0x3AD), (0x3B7, 0x301, 0x3AE), (0x3B9, 0x301, 0x3AF), (0x3B9, 0x308, 0x3CA),
    (0x3BF, 0x301, 0x3CC), (0x3C5, 0x301, 0x3CD), (0x3C5, 0x308, 0x3CB), (0x3C9, 0x301, 0x3CE), (0x3CA, 0x301, 0x390),
    (0x3CB, 0x301, 0x3B0), (0x3D2, 0x301, 0x3D3), (0x3D2, 0x308, 0x3D4), (0x406, 0x308, 0x407), (0x410, 0x306, 0x4D0),
    (0x410, 0x308, 0x4D2), (0x413, 0x301, 0x403), (0x415, 0x300, 0x400), (0x415, 0x306, 0x4D6), (0x415, 0x308, 0x401),
    (0x416, 0x306, 0x4C1), (0x416, 0x308, 0x4DC), (0x417, 0x308, 0x4DE), (0x418, 0x300, 0x40D), (0x418, 0x304, 0x4E2),
    (0x418, 0x306, 0x419), (0x418, 0x308, 0x4E4), (0x41A, 0x301, 0x40C), (0x41E, 0x308, 0x4E6), (0x423, 0x304, 0x4EE),
    (0x423, 0x306, 0x40E), (0x423, 0x308, 0x4F0), (0x423, 0x30B, 0x4F2), (0x427, 0x308, 0x4F4), (0x42B, 0x308, 0x4F8),
    (0x42D, 0x308, 0x4EC), (0x430, 0x306, 0x4D1), (0x430, 0x308, 0x4D3), (0x433, 0x301, 0x453), (0x435, 0x300, 0x450),
    (0x435, 0x306, 0x4D7), (0x435, 0x308, 0x451), (0x436, 0x306, 0x4C2), (0x436, 0x308, 0x4DD), (0x437, 0x308, 0x4DF),
    (0x438, 0x300, 0x45D), (0x438, 0x304, 0x4E3), (0x438, 0x306, 0x439), (0x438, 0x308, 0x4E5), (0x43A, 0x301, 0x45C),
    (0x43E, 0x308, 0x4E7), (0x443, 0x304, 0x4EF), (0x443, 0x306, 0x45E), (0x443, 0x308, 0x4F1), (0x443, 0x30B, 0x4F3),
    (0x447, 0x308, 0x4F5), (0x44B, 0x308, 0x4F9), (0x44D, 0x308, 0x4ED), (0x456, 0x308, 0x457), (0x474, 0x30F, 0x476),
    (0x475, 0x30F, 0x477), (0x4D8, 0x308, 0x4DA), (0x4D9, 0x308, 0x4DB), (0x4E8, 0x308, 0x4EA), (0x4E9, 0x308, 0x4EB),
    (0x1E36, 0x304, 0x1E38), (0x1E37, 0x304, 0x1E39), (0x1E5A, 0x304, 0x1E5C), (0x1E5B, 0x304, 0x1E5D),
    (0x1E62, 0x307, 0x1E68), (0x1E63, 0x307, 0x1E69), (0x1EA0, 0x302, 0x1EAC), (0x1EA0, 0x306, 0x1EB6),
    (0x1EA1, 0x302, 0x1EAD), (0x1EA1, 0x306, 0x1EB7), (0x1EB8, 0x302, 0x1EC6), (0x1EB9, 0x302, 0x1EC7),
    (0x1ECC, 0x302, 0x1ED8), (0x1ECD, 0x302, 0x1ED9),
];
