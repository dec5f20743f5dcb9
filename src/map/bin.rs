//! The map's binary files: a little-endian byte writer and a bounds-checked reader whose every failure
//! names the file, the field and the byte offset, so a truncated or corrupt file is an error, never a panic
//! or an allocation sized by garbage.
//!
//! Each binary part is `magic (8 bytes) · version (u32) · body length (u64) · body`, where the body is
//! deflated (zlib) when the part says so. Integers that are usually small (counts, hit counts, ids) are
//! LEB128 varints: the voxel grid's statistics are mostly single-digit, and a varint stores them in one byte
//! instead of four. Float arrays are byte-shuffled before deflation (all first bytes, then all second
//! bytes, …): the exponent bytes of neighbouring values agree and compress, the mantissa bytes do not, and
//! interleaved they hide each other from the compressor.

use std::io::{Read, Write};
use std::path::{Path, PathBuf};

/// Signed values near zero as small unsigned ones: 0, -1, 1, -2, … → 0, 1, 2, 3, ….
pub fn zigzag(v: i64) -> u64 {
    ((v << 1) ^ (v >> 63)) as u64
}

pub fn unzigzag(v: u64) -> i64 {
    ((v >> 1) as i64) ^ -((v & 1) as i64)
}

/// Upper bound on any element count read from a file: a count larger than the bytes left cannot be real
/// (every element takes at least one byte), so allocations never exceed the file's size.
fn plausible(count: u64, left: usize) -> bool {
    count <= left as u64
}

/// Errors of the map's binary files.
#[derive(Debug, thiserror::Error)]
pub enum BinError {
    #[error("{path}: {what} at byte {offset}: {why}")]
    Bad { path: PathBuf, what: String, offset: usize, why: String },
}

#[derive(Default)]
pub struct ByteWriter {
    pub bytes: Vec<u8>,
}

impl ByteWriter {
    pub fn u8(&mut self, v: u8) {
        self.bytes.push(v);
    }
    pub fn u16(&mut self, v: u16) {
        self.bytes.extend_from_slice(&v.to_le_bytes());
    }
    pub fn u32(&mut self, v: u32) {
        self.bytes.extend_from_slice(&v.to_le_bytes());
    }
    pub fn u64(&mut self, v: u64) {
        self.bytes.extend_from_slice(&v.to_le_bytes());
    }
    pub fn f32(&mut self, v: f32) {
        self.bytes.extend_from_slice(&v.to_le_bytes());
    }
    pub fn f32s(&mut self, v: &[f32]) {
        for x in v {
            self.f32(*x);
        }
    }
    /// LEB128: seven bits per byte, the high bit set on every byte but the last.
    pub fn var(&mut self, mut v: u64) {
        loop {
            let byte = (v & 0x7f) as u8;
            v >>= 7;
            if v == 0 {
                self.bytes.push(byte);
                return;
            }
            self.bytes.push(byte | 0x80);
        }
    }
    /// Zig-zag then LEB128, for signed values near zero.
    pub fn var_i(&mut self, v: i64) {
        self.var(zigzag(v));
    }
    pub fn str(&mut self, s: &str) {
        self.var(s.len() as u64);
        self.bytes.extend_from_slice(s.as_bytes());
    }
    /// A float array, byte-shuffled (see the module documentation).
    pub fn shuffled_f32s(&mut self, values: &[f32]) {
        self.var(values.len() as u64);
        let start = self.bytes.len();
        self.bytes.resize(start + 4 * values.len(), 0);
        let n = values.len();
        for (i, v) in values.iter().enumerate() {
            for (plane, byte) in v.to_le_bytes().into_iter().enumerate() {
                self.bytes[start + plane * n + i] = byte;
            }
        }
    }
}

pub struct ByteReader<'a> {
    path: &'a Path,
    bytes: &'a [u8],
    at: usize,
}

impl<'a> ByteReader<'a> {
    pub fn new(path: &'a Path, bytes: &'a [u8]) -> Self {
        Self { path, bytes, at: 0 }
    }

    pub fn error(&self, what: &str, why: impl Into<String>) -> BinError {
        BinError::Bad { path: self.path.to_path_buf(), what: what.to_string(), offset: self.at, why: why.into() }
    }

    pub fn left(&self) -> usize {
        self.bytes.len() - self.at
    }

    pub fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8], BinError> {
        if n > self.left() {
            return Err(self.error(what, format!("needs {n} bytes, the file ends after {}", self.left())));
        }
        let s = &self.bytes[self.at..self.at + n];
        self.at += n;
        Ok(s)
    }

    fn array<const N: usize>(&mut self, what: &str) -> Result<[u8; N], BinError> {
        let s = self.take(N, what)?;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        Ok(a)
    }

    pub fn u8(&mut self, what: &str) -> Result<u8, BinError> {
        Ok(self.array::<1>(what)?[0])
    }
    pub fn u16(&mut self, what: &str) -> Result<u16, BinError> {
        Ok(u16::from_le_bytes(self.array(what)?))
    }
    pub fn u32(&mut self, what: &str) -> Result<u32, BinError> {
        Ok(u32::from_le_bytes(self.array(what)?))
    }
    pub fn u64(&mut self, what: &str) -> Result<u64, BinError> {
        Ok(u64::from_le_bytes(self.array(what)?))
    }
    pub fn f32(&mut self, what: &str) -> Result<f32, BinError> {
        Ok(f32::from_le_bytes(self.array(what)?))
    }
    pub fn f32s<const N: usize>(&mut self, what: &str) -> Result<[f32; N], BinError> {
        let mut out = [0.0; N];
        for v in &mut out {
            *v = self.f32(what)?;
        }
        Ok(out)
    }
    pub fn var(&mut self, what: &str) -> Result<u64, BinError> {
        let mut v = 0u64;
        for shift in (0..64).step_by(7) {
            let byte = self.u8(what)?;
            v |= u64::from(byte & 0x7f) << shift;
            if byte & 0x80 == 0 {
                return Ok(v);
            }
        }
        Err(self.error(what, "a varint longer than 64 bits"))
    }
    pub fn var_u32(&mut self, what: &str) -> Result<u32, BinError> {
        let v = self.var(what)?;
        u32::try_from(v).map_err(|_| self.error(what, format!("{v} does not fit 32 bits")))
    }
    pub fn var_i(&mut self, what: &str) -> Result<i64, BinError> {
        Ok(unzigzag(self.var(what)?))
    }
    pub fn var_i32(&mut self, what: &str) -> Result<i32, BinError> {
        let v = self.var_i(what)?;
        i32::try_from(v).map_err(|_| self.error(what, format!("{v} does not fit 32 bits")))
    }
    /// A count of elements that take at least `min_bytes` each.
    pub fn count(&mut self, what: &str, min_bytes: usize) -> Result<usize, BinError> {
        let n = self.var(what)?;
        if !plausible(n.saturating_mul(min_bytes.max(1) as u64), self.left()) {
            return Err(self.error(what, format!("a count of {n}, more than the {} bytes left can hold", self.left())));
        }
        Ok(n as usize)
    }
    pub fn str(&mut self, what: &str) -> Result<String, BinError> {
        let n = self.count(what, 1)?;
        let s = self.take(n, what)?;
        String::from_utf8(s.to_vec()).map_err(|_| self.error(what, "not UTF-8"))
    }
    pub fn shuffled_f32s(&mut self, what: &str) -> Result<Vec<f32>, BinError> {
        let n = self.count(what, 4)?;
        let planes = self.take(4 * n, what)?;
        Ok((0..n)
            .map(|i| f32::from_le_bytes([planes[i], planes[n + i], planes[2 * n + i], planes[3 * n + i]]))
            .collect())
    }
    pub fn finish(&self, what: &str) -> Result<(), BinError> {
        match self.left() {
            0 => Ok(()),
            n => Err(self.error(what, format!("{n} bytes after the end of the data"))),
        }
    }
}

/// Deflate level of the binary parts: level 1 keeps a save of the living room's map well under a second,
/// and the higher levels gain a few per cent on data that is mostly floats.
const DEFLATE_LEVEL: u32 = 1;

/// A part's bytes: header, then the (deflated) body.
pub fn encode_part(magic: &[u8; 8], version: u32, body: &[u8]) -> Vec<u8> {
    let mut encoder = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::new(DEFLATE_LEVEL));
    encoder.write_all(body).expect("writing into memory");
    let packed = encoder.finish().expect("writing into memory");
    let mut w = ByteWriter::default();
    w.bytes.extend_from_slice(magic);
    w.u32(version);
    w.u64(body.len() as u64);
    w.bytes.extend_from_slice(&packed);
    w.bytes
}

/// Largest inflated body accepted: far above any real map's part (the living room's largest is tens of
/// MB), low enough that a forged length cannot exhaust memory.
const MAX_BODY_BYTES: u64 = 8 << 30;

/// The body of a part, checked against its magic and version.
pub fn decode_part(path: &Path, bytes: &[u8], magic: &[u8; 8], max_version: u32) -> Result<Vec<u8>, BinError> {
    Ok(decode_versioned_part(path, bytes, magic, max_version)?.1)
}

/// The version (1 to `max_version`) and body of a part, for a part whose layout changed between versions.
pub fn decode_versioned_part(
    path: &Path,
    bytes: &[u8],
    magic: &[u8; 8],
    max_version: u32,
) -> Result<(u32, Vec<u8>), BinError> {
    let mut r = ByteReader::new(path, bytes);
    let found = r.take(8, "magic")?;
    if found != magic {
        return Err(r.error(
            "magic",
            format!("expected {:?}, found {:?}", String::from_utf8_lossy(magic), String::from_utf8_lossy(found)),
        ));
    }
    let version = r.u32("version")?;
    if version == 0 || version > max_version {
        return Err(r.error("version", format!("{version}, this dgsg reads versions 1 to {max_version}")));
    }
    let length = r.u64("body length")?;
    if length > MAX_BODY_BYTES {
        return Err(r.error("body length", format!("{length} bytes, more than any map part")));
    }
    let packed = r.take(r.left(), "body")?;
    let mut body = Vec::with_capacity(length.min(1 << 28) as usize);
    flate2::read::ZlibDecoder::new(packed).take(length + 1).read_to_end(&mut body).map_err(|e| BinError::Bad {
        path: path.to_path_buf(),
        what: "body".into(),
        offset: 20,
        why: e.to_string(),
    })?;
    if body.len() as u64 != length {
        return Err(BinError::Bad {
            path: path.to_path_buf(),
            what: "body".into(),
            offset: 20,
            why: format!("inflates to {} bytes, the header says {length}", body.len()),
        });
    }
    Ok((version, body))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn values_round_trip() {
        let mut w = ByteWriter::default();
        for v in [0u64, 1, 127, 128, 300, u64::from(u32::MAX), u64::MAX] {
            w.var(v);
        }
        for v in [0i64, -1, 1, -64, 64, i64::from(i32::MIN), i64::from(i32::MAX)] {
            w.var_i(v);
        }
        w.shuffled_f32s(&[1.5, -0.0, f32::MIN_POSITIVE, 3.25e7]);
        w.str("tv stand");
        let path = Path::new("test.bin");
        let part = encode_part(b"DGSGTEST", 1, &w.bytes);
        let body = decode_part(path, &part, b"DGSGTEST", 1).unwrap();
        let mut r = ByteReader::new(path, &body);
        for v in [0u64, 1, 127, 128, 300, u64::from(u32::MAX), u64::MAX] {
            assert_eq!(r.var("v").unwrap(), v);
        }
        for v in [0i64, -1, 1, -64, 64, i64::from(i32::MIN), i64::from(i32::MAX)] {
            assert_eq!(r.var_i("v").unwrap(), v);
        }
        let floats = r.shuffled_f32s("f").unwrap();
        assert_eq!(
            floats.iter().map(|f| f.to_bits()).collect::<Vec<_>>(),
            [1.5f32, -0.0, f32::MIN_POSITIVE, 3.25e7].map(f32::to_bits)
        );
        assert_eq!(r.str("s").unwrap(), "tv stand");
        r.finish("end").unwrap();
    }

    #[test]
    fn bad_parts_are_errors_that_name_the_file() {
        let path = Path::new("voxels.bin");
        let part = encode_part(b"DGSGTEST", 1, b"some body");
        for bad in [&part[..5], &part[..part.len() - 3]] {
            let e = decode_part(path, bad, b"DGSGTEST", 1).unwrap_err().to_string();
            assert!(e.contains("voxels.bin"), "{e}");
        }
        let e = decode_part(path, &part, b"DGSGTEST", 0).unwrap_err().to_string();
        assert!(e.contains("version") && e.contains("1"), "{e}");
        let e = decode_part(path, &part, b"DGSGOTHR", 1).unwrap_err().to_string();
        assert!(e.contains("magic"), "{e}");
        // A count larger than the bytes left is refused before any allocation.
        let mut w = ByteWriter::default();
        w.var(1 << 40);
        let mut r = ByteReader::new(path, &w.bytes);
        assert!(r.count("blocks", 1).is_err());
    }
}
