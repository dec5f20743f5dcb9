//! dgsg::onnx::tokenizer against upstream: the real CLIP vocabulary (DGSG_CLIP_VOCAB) and the ids that
//! open_clip's own tokenizer.py gives for the same strings (scripts/clip_reference_tokens.py, run with
//! DGSG_PYTHON). Without those two the comparison says so and passes; the synthetic-vocabulary tests always run.

mod common;

use std::io::Write;
use std::path::Path;
use std::process::{Command, Stdio};

use dgsg::onnx::tokenizer::ClipTokenizer;

const CONTEXT_LENGTH: usize = 77;

/// Strings whose upstream ids the tokenizer must reproduce exactly.
const REFERENCE_TEXTS: &[&str] = &[
    "",
    "   ",
    "mug",
    "a mug",
    "the mug on the coffee table",
    "a photo of a chair",
    "red chair next to the window",
    "where did I leave my keys?",
    "potted plant",
    "laptop, keyboard and mouse",
    "TV remote",
    "USB-C cable",
    "Kitchen Sink",
    "BOOKSHELF",
    "a black-and-white cat sleeping on the sofa",
    "it's",
    "they'll",
    "we're here, you've been, I'm done, he'd go, don't",
    "IT'S LOUD",
    "rock 'n' roll",
    "''s",
    "the 3 cups",
    "2024",
    "room 101, shelf 7b",
    "3.14159",
    "1/2 cup",
    "100% cotton",
    "$5.99",
    "#hashtag @mention",
    "hello!!! ... ???",
    "a,b;c:d",
    "(parenthesized) [bracketed] {braced}",
    "snake_case_label",
    "email@example.com",
    "https://example.com/path?q=1",
    "café",
    "naïve façade",
    "Über straße",
    "São Paulo",
    "cafe\u{301} Ame\u{301}lie, e\u{301}\u{301}, o\u{308}\u{301}",
    "и\u{306}огурт и е\u{308}лка",
    "ΣΊΣΥΦΟΣ",
    "москва",
    "日本語のテキスト",
    "一只猫",
    "한국어",
    "مرحبا",
    "🙂",
    "a cup of ☕ and a 🍩",
    "👩‍👩‍👧 family",
    "&amp;",
    "Tom &amp; Jerry",
    "&lt;b&gt;bold&lt;/b&gt;",
    "&amp;amp;amp;",
    "&quot;quoted&quot; &#39;single&#39;",
    "&#65;&#x42;&#67",
    "fish &amp chips &notit;",
    "<b>&amp;amp;</b>",
    "  lots   of\twhitespace\n\nand\r\nnewlines  ",
    "it’s “curly”",
    "ﬁne ﬂowers",
    "Ｆｕｌｌｗｉｄｔｈ　ｔｅｘｔ！",
    "tab\u{b}vertical\u{c}feed",
    "zero\u{200b}width",
    "\u{feff}bom",
    "Ⅻ chapter",
    "x²+y³",
    "antidisestablishmentarianism",
    "supercalifragilisticexpialidocious",
    "a very long description of the scene: there is a wooden table in the middle of the room, with four chairs \
     around it, a lamp on the left, a bookshelf full of old books against the wall, a window with white curtains, \
     a plant in the corner, a rug on the floor, a painting of a ship above the fireplace, two cushions on the \
     sofa, a remote control next to a cup of tea, and a small dog asleep in a basket by the door",
];

fn reference_ids(python: &std::ffi::OsStr, texts: &[&str]) -> (Vec<Vec<u32>>, Vec<Vec<u32>>) {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/clip_reference_tokens.py");
    let mut child = Command::new(python)
        .arg(&script)
        .arg(CONTEXT_LENGTH.to_string())
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("run DGSG_PYTHON");
    child.stdin.take().unwrap().write_all(serde_json::to_string(texts).unwrap().as_bytes()).unwrap();
    let run = child.wait_with_output().unwrap();
    common::assert_script_ran(python, &script, &run);
    let reply: serde_json::Value = serde_json::from_slice(&run.stdout).unwrap();
    let lists = |key: &str| -> Vec<Vec<u32>> {
        reply[key]
            .as_array()
            .unwrap()
            .iter()
            .map(|ids| ids.as_array().unwrap().iter().map(|id| id.as_u64().unwrap() as u32).collect())
            .collect()
    };
    (lists("encode"), lists("tokenize"))
}

#[test]
fn matches_upstream_open_clip_tokenizer() {
    let Some([python, vocab]) =
        common::tools(["DGSG_PYTHON", "DGSG_CLIP_VOCAB"], "to compare with open_clip's tokenizer")
    else {
        return;
    };
    let started = std::time::Instant::now();
    let tokenizer = ClipTokenizer::from_file(Path::new(&vocab)).unwrap();
    eprintln!("loaded {} in {:?}", vocab.to_string_lossy(), started.elapsed());
    assert_eq!(tokenizer.vocab_size(), 49408);
    assert_eq!((tokenizer.start_of_text(), tokenizer.end_of_text()), (49406, 49407));

    let (encoded, tokenized) = reference_ids(&python, REFERENCE_TEXTS);
    assert_eq!((encoded.len(), tokenized.len()), (REFERENCE_TEXTS.len(), REFERENCE_TEXTS.len()));
    let mut mismatches = Vec::new();
    for ((text, expected_ids), expected_tokens) in REFERENCE_TEXTS.iter().zip(&encoded).zip(&tokenized) {
        let ids = tokenizer.encode(text);
        let tokens = tokenizer.tokenize(text, CONTEXT_LENGTH);
        if &ids != expected_ids || &tokens != expected_tokens {
            mismatches.push(format!("{text:?}: encode {ids:?}, upstream {expected_ids:?}"));
        }
    }
    eprintln!("{} of {} strings match upstream", REFERENCE_TEXTS.len() - mismatches.len(), REFERENCE_TEXTS.len());
    assert!(mismatches.is_empty(), "differs from open_clip:\n{}", mismatches.join("\n"));
    assert!(encoded.last().unwrap().len() > CONTEXT_LENGTH, "the long string should need truncating");

    // Words come from the cache after the first call.
    let phrase = "the red mug on the wooden coffee table next to the window";
    tokenizer.encode(phrase);
    let started = std::time::Instant::now();
    for _ in 0..100 {
        std::hint::black_box(tokenizer.tokenize(phrase, CONTEXT_LENGTH));
    }
    eprintln!("tokenize of a 12-word phrase, cached: {:?}", started.elapsed() / 100);
    fuzz(&tokenizer, 2000);
}

/// A tiny vocabulary whose ids can be worked out by hand: bytes in bytes_to_unicode order ('!' = 0 ... '~' = 93,
/// 0xA1.. = 94.., 0xAE.. = 106..; then the unprintable bytes from 188: 0x00..0x20, 0x7F..0xA0, 0xAD), the same
/// with </w> from 256, the merges from 512, then the two special tokens.
const SYNTHETIC_MERGES: &str = "#version: 0.2\nh e\nl o</w>\nhe l\nhel lo</w>\n";

#[test]
fn synthetic_vocabulary_ids() {
    let tokenizer = ClipTokenizer::from_merges_text(SYNTHETIC_MERGES, "synthetic").unwrap();
    assert_eq!(tokenizer.vocab_size(), 512 + 4 + 2);
    assert_eq!((tokenizer.start_of_text(), tokenizer.end_of_text()), (516, 517));
    // h e l l o</w> → he l l o</w> → he l lo</w> → hel lo</w> → hello</w>.
    assert_eq!(tokenizer.encode("hello"), [515]);
    assert_eq!(tokenizer.encode("  Hello\n HELLO! "), [515, 515, 256]);
    // No merge applies: 'l' = 0x6c - 0x21, 'o' = 0x6f - 0x21, "l</w>" = 256 + 75.
    assert_eq!(tokenizer.encode("lol"), [75, 78, 331]);
    // "'s" is a piece of its own: 'i', "t</w>", '\'', "s</w>".
    assert_eq!(tokenizer.encode("it's"), [72, 339, 6, 338]);
    // é = C3 A9, both printable: 106 + 0x15, 256 + 94 + 8. ā = C4 81; 0x81 is the third of 0x7F..: 256 + 221 + 2.
    assert_eq!(tokenizer.encode("é"), [127, 358]);
    assert_eq!(tokenizer.encode("ā"), [128, 479]);
    assert_eq!(tokenizer.encode("a <|endoftext|>"), [256 + 64, 517]);
    assert_eq!(tokenizer.encode("&amp;"), tokenizer.encode("&"));
    assert!(tokenizer.encode("").is_empty());

    assert_eq!(tokenizer.tokenize("hello", 5), [516, 515, 517, 0, 0]);
    assert_eq!(tokenizer.tokenize("hello hello hello", 4), [516, 515, 515, 517]);
    assert_eq!(tokenizer.tokenize("hello", 1), [517]);
    assert!(tokenizer.tokenize("hello", 0).is_empty());
    fuzz(&tokenizer, 2000);
}

#[test]
fn malformed_merges_name_the_line() {
    let error = ClipTokenizer::from_merges_text("#version: 0.2\nh e\nlonely\n", "bad.txt").err().unwrap().to_string();
    assert!(error.contains("bad.txt") && error.contains("line 3") && error.contains("lonely"), "{error}");
    let error = ClipTokenizer::from_merges_text("#v\na b c\n", "three.txt").err().unwrap().to_string();
    assert!(error.contains("three.txt") && error.contains("line 2"), "{error}");
    assert!(ClipTokenizer::from_merges_text("", "empty.txt").err().unwrap().to_string().contains("empty.txt"));

    let dir = tempfile::tempdir().unwrap();
    let not_utf8 = dir.path().join("merges.txt");
    std::fs::write(&not_utf8, b"#v\nh e\nl \xff\n").unwrap();
    let error = ClipTokenizer::from_file(&not_utf8).err().unwrap().to_string();
    assert!(error.contains("merges.txt") && error.contains("line 3"), "{error}");
    // Gzip is recognised by its content, whatever the name.
    let packed = dir.path().join("merges.bin");
    let mut encoder = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::default());
    encoder.write_all(SYNTHETIC_MERGES.as_bytes()).unwrap();
    std::fs::write(&packed, encoder.finish().unwrap()).unwrap();
    assert_eq!(ClipTokenizer::from_file(&packed).unwrap().encode("hello"), [515]);
}

/// Random bytes read as lossy UTF-8, and random code points, must tokenize without panicking.
fn fuzz(tokenizer: &ClipTokenizer, rounds: usize) {
    let mut state = 0x9e37_79b9_7f4a_7c15u64;
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    for round in 0..rounds {
        let len = (next() % 64) as usize;
        let text = if round % 2 == 0 {
            let bytes: Vec<u8> = (0..len).map(|_| next() as u8).collect();
            String::from_utf8_lossy(&bytes).into_owned()
        } else {
            // Mostly the characters cleaning treats specially: '&', '#', ';', digits, quotes, C1, fullwidth.
            let alphabet = ['&', '#', ';', 'x', '1', '9', 'a', 'm', 'p', '\'', 's', ' ', '<', '|'];
            (0..len)
                .map(|_| match next() % 4 {
                    0 => char::from_u32((next() % 0x11_0000) as u32).unwrap_or('?'),
                    1 => char::from_u32(0x80 + (next() % 0xff80) as u32).unwrap_or('?'),
                    _ => alphabet[(next() % alphabet.len() as u64) as usize],
                })
                .collect()
        };
        let ids = tokenizer.encode(&text);
        assert!(ids.iter().all(|&id| (id as usize) < tokenizer.vocab_size()), "{text:?}");
        assert_eq!(tokenizer.tokenize(&text, CONTEXT_LENGTH).len(), CONTEXT_LENGTH, "{text:?}");
    }
}
