//! Gaussians as a 3D Gaussian Splatting PLY in the INRIA layout, the file every 3DGS viewer and tool reads:
//! one `vertex` element with `x y z nx ny nz f_dc_0 f_dc_1 f_dc_2 opacity scale_0 scale_1 scale_2 rot_0 rot_1
//! rot_2 rot_3` as little-endian floats (opacity as the logit, scales as natural logs, the rotation w first
//! and not necessarily normalized), followed by dgsg's `instance_id` (uint, 0 for none). `f_dc_k` is the
//! degree-0 spherical-harmonic coefficient, the same value dgsg keeps (`Gaussian::sh0`).
//!
//! The reader takes what other tools write: ASCII or either binary byte order, the properties in any order
//! and of any scalar type, extra elements and properties (higher SH bands `f_rest_*` are dropped: dgsg renders
//! degree 0), and reports every problem with the file, the element, the property and the vertex.

use dgsg_components::scene::GaussianRow;
use std::path::Path;

/// The INRIA properties, in their order.
pub const INRIA_PROPERTIES: [&str; 17] = [
    "x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2", "rot_0",
    "rot_1", "rot_2", "rot_3",
];
pub const INSTANCE_PROPERTY: &str = "instance_id";
/// The file's name in a map generation.
pub const PLY_NAME: &str = "gaussians.ply";

/// Largest header accepted: a real one is a few hundred bytes.
const MAX_HEADER_BYTES: usize = 64 * 1024;

#[derive(Debug, thiserror::Error)]
#[error("{path}: {message}")]
pub struct PlyError {
    pub path: String,
    pub message: String,
}

fn err(path: &Path, message: impl Into<String>) -> PlyError {
    PlyError { path: path.display().to_string(), message: message.into() }
}

/// What a PLY held.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PlyGaussians {
    pub rows: Vec<GaussianRow>,
    /// Per row, when the file has an `instance_id` property.
    pub instance_ids: Option<Vec<u32>>,
    /// `f_rest_*` properties that were dropped (higher SH bands).
    pub dropped_sh_rest: usize,
}

/// The file's bytes: header, then one 72-byte record per Gaussian.
pub fn write(rows: &[GaussianRow], instance_ids: &[u32]) -> Vec<u8> {
    assert_eq!(rows.len(), instance_ids.len(), "one instance id per row");
    let mut header = String::from("ply\nformat binary_little_endian 1.0\ncomment written by dgsg ");
    header.push_str(env!("CARGO_PKG_VERSION"));
    header.push_str(&format!("\nelement vertex {}\n", rows.len()));
    for name in INRIA_PROPERTIES {
        header.push_str(&format!("property float {name}\n"));
    }
    header.push_str(&format!("property uint {INSTANCE_PROPERTY}\nend_header\n"));
    let mut bytes = Vec::with_capacity(header.len() + rows.len() * 72);
    bytes.extend_from_slice(header.as_bytes());
    for (row, id) in rows.iter().zip(instance_ids) {
        let values: [f32; 17] = [
            row.mean[0],
            row.mean[1],
            row.mean[2],
            0.0,
            0.0,
            0.0,
            row.sh0[0],
            row.sh0[1],
            row.sh0[2],
            row.opacity_logit,
            row.log_scale[0],
            row.log_scale[1],
            row.log_scale[2],
            row.rotation[0],
            row.rotation[1],
            row.rotation[2],
            row.rotation[3],
        ];
        for v in values {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        bytes.extend_from_slice(&id.to_le_bytes());
    }
    bytes
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Format {
    Ascii,
    Little,
    Big,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn parse(name: &str) -> Option<Scalar> {
        Some(match name {
            "char" | "int8" => Scalar::I8,
            "uchar" | "uint8" => Scalar::U8,
            "short" | "int16" => Scalar::I16,
            "ushort" | "uint16" => Scalar::U16,
            "int" | "int32" => Scalar::I32,
            "uint" | "uint32" => Scalar::U32,
            "float" | "float32" => Scalar::F32,
            "double" | "float64" => Scalar::F64,
            _ => return None,
        })
    }

    fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::F64 => 8,
        }
    }

    /// The value at the start of `b` (at least `size` bytes).
    fn read(self, b: &[u8], format: Format) -> f64 {
        macro_rules! num {
            ($t:ty, $n:literal) => {{
                let a: [u8; $n] = b[..$n].try_into().expect("sized by the caller");
                if format == Format::Big { <$t>::from_be_bytes(a) as f64 } else { <$t>::from_le_bytes(a) as f64 }
            }};
        }
        match self {
            Scalar::I8 => b[0] as i8 as f64,
            Scalar::U8 => b[0] as f64,
            Scalar::I16 => num!(i16, 2),
            Scalar::U16 => num!(u16, 2),
            Scalar::I32 => num!(i32, 4),
            Scalar::U32 => num!(u32, 4),
            Scalar::F32 => num!(f32, 4),
            Scalar::F64 => num!(f64, 8),
        }
    }
}

#[derive(Clone, Debug)]
enum Property {
    Scalar {
        name: String,
        kind: Scalar,
    },
    /// A list: its count type and element type (read past, never used for Gaussians).
    List {
        name: String,
        count: Scalar,
        item: Scalar,
    },
}

impl Property {
    fn name(&self) -> &str {
        match self {
            Property::Scalar { name, .. } | Property::List { name, .. } => name,
        }
    }
}

#[derive(Clone, Debug)]
struct Element {
    name: String,
    count: usize,
    properties: Vec<Property>,
}

struct Header {
    format: Format,
    elements: Vec<Element>,
    body_start: usize,
}

fn parse_header(path: &Path, bytes: &[u8]) -> Result<Header, PlyError> {
    if !bytes.starts_with(b"ply\n") && !bytes.starts_with(b"ply\r\n") {
        return Err(err(path, "not a PLY file (it does not start with `ply`)"));
    }
    let window = &bytes[..bytes.len().min(MAX_HEADER_BYTES)];
    let end = window
        .windows(b"end_header".len())
        .position(|w| w == b"end_header")
        .ok_or_else(|| err(path, format!("no `end_header` in the first {MAX_HEADER_BYTES} bytes")))?;
    let mut body_start = end + b"end_header".len();
    // The header ends with its line break (\n, or \r\n from some writers).
    if bytes.get(body_start) == Some(&b'\r') {
        body_start += 1;
    }
    if bytes.get(body_start) != Some(&b'\n') {
        return Err(err(path, "`end_header` is not followed by a line break"));
    }
    body_start += 1;
    let text = std::str::from_utf8(&bytes[..end]).map_err(|_| err(path, "the header is not text"))?;
    let mut format = None;
    let mut elements: Vec<Element> = Vec::new();
    for (i, line) in text.lines().enumerate().skip(1) {
        let line_no = i + 1;
        let words: Vec<&str> = line.split_whitespace().collect();
        match words.as_slice() {
            [] | ["comment", ..] | ["obj_info", ..] => {}
            ["format", f, version] => {
                if !version.starts_with('1') {
                    return Err(err(path, format!("header line {line_no}: format version {version}, expected 1.0")));
                }
                format = Some(match *f {
                    "ascii" => Format::Ascii,
                    "binary_little_endian" => Format::Little,
                    "binary_big_endian" => Format::Big,
                    other => return Err(err(path, format!("header line {line_no}: unknown format `{other}`"))),
                });
            }
            ["element", name, count] => {
                let count: usize = count.parse().map_err(|_| {
                    err(path, format!("header line {line_no}: element `{name}` has count `{count}`, expected a number"))
                })?;
                elements.push(Element { name: name.to_string(), count, properties: Vec::new() });
            }
            ["property", "list", count, item, name] => {
                let element = elements
                    .last_mut()
                    .ok_or_else(|| err(path, format!("header line {line_no}: a property before any element")))?;
                let (Some(count), Some(item)) = (Scalar::parse(count), Scalar::parse(item)) else {
                    return Err(err(path, format!("header line {line_no}: unknown type in `{line}`")));
                };
                element.properties.push(Property::List { name: name.to_string(), count, item });
            }
            ["property", kind, name] => {
                let element = elements
                    .last_mut()
                    .ok_or_else(|| err(path, format!("header line {line_no}: a property before any element")))?;
                let kind = Scalar::parse(kind)
                    .ok_or_else(|| err(path, format!("header line {line_no}: unknown property type `{kind}`")))?;
                element.properties.push(Property::Scalar { name: name.to_string(), kind });
            }
            _ => return Err(err(path, format!("header line {line_no}: cannot read `{line}`"))),
        }
    }
    let format = format.ok_or_else(|| err(path, "the header has no `format` line"))?;
    Ok(Header { format, elements, body_start })
}

/// Reads the Gaussians of a 3DGS PLY.
pub fn read(path: &Path, bytes: &[u8]) -> Result<PlyGaussians, PlyError> {
    let header = parse_header(path, bytes)?;
    let vertex_at = header
        .elements
        .iter()
        .position(|e| e.name == "vertex")
        .ok_or_else(|| err(path, "no `vertex` element: not a point or Gaussian file"))?;
    let vertex = &header.elements[vertex_at];
    let column = |name: &str| -> Option<usize> { vertex.properties.iter().position(|p| p.name() == name) };
    if column("f_dc_0").is_none() && column("red").is_some() {
        return Err(err(
            path,
            "the vertices have `red green blue` and no `f_dc_0`: a coloured point cloud, not 3D Gaussians",
        ));
    }
    let mut columns = [0usize; 17];
    for (slot, name) in columns.iter_mut().zip(INRIA_PROPERTIES) {
        // The normals are unused by 3DGS and some writers leave them out.
        if name.starts_with('n') {
            *slot = column(name).unwrap_or(usize::MAX);
            continue;
        }
        *slot = column(name)
            .ok_or_else(|| err(path, format!("the `vertex` element has no `{name}` property, which a 3DGS PLY has")))?;
        if matches!(vertex.properties[*slot], Property::List { .. }) {
            return Err(err(path, format!("vertex property `{name}` is a list, expected a number")));
        }
    }
    let instance_column = column(INSTANCE_PROPERTY);
    let dropped_sh_rest = vertex.properties.iter().filter(|p| p.name().starts_with("f_rest_")).count();

    let mut values = vec![0f64; vertex.properties.len()];
    let mut rows = Vec::new();
    let mut ids = instance_column.map(|_| Vec::new());
    let mut body = Body { path, bytes, at: header.body_start, format: header.format };
    for (e, element) in header.elements.iter().enumerate() {
        // Every element is read in order (the vertex element need not be the first); elements after the
        // vertices are not needed.
        if e > vertex_at {
            break;
        }
        // An element without properties takes no bytes: nothing to read past (and a forged count of
        // billions must not spin).
        if element.properties.is_empty() {
            continue;
        }
        if e == vertex_at {
            // The records cannot outnumber the bytes left (a binary record takes at least one byte, an
            // ASCII one at least two), so a forged count fails before the allocation.
            if element.count > body.bytes.len().saturating_sub(body.at) {
                return Err(err(
                    path,
                    format!("the header promises {} vertices, more than the file's bytes can hold", element.count),
                ));
            }
            rows.reserve(element.count);
        }
        for index in 0..element.count {
            body.record(element, index, &mut values)?;
            if e != vertex_at {
                continue;
            }
            let v = |k: usize| values[columns[k]] as f32;
            for (k, name) in INRIA_PROPERTIES.iter().enumerate() {
                if columns[k] != usize::MAX && !v(k).is_finite() {
                    return Err(err(path, format!("vertex {index}: `{name}` is {}, expected a finite number", v(k))));
                }
            }
            rows.push(GaussianRow {
                mean: [v(0), v(1), v(2)],
                sh0: [v(6), v(7), v(8)],
                opacity_logit: v(9),
                log_scale: [v(10), v(11), v(12)],
                rotation: [v(13), v(14), v(15), v(16)],
            });
            if let (Some(ids), Some(c)) = (ids.as_mut(), instance_column) {
                let id = values[c];
                if !(0.0..=f64::from(u32::MAX)).contains(&id) || id.fract() != 0.0 {
                    return Err(err(
                        path,
                        format!("vertex {index}: `instance_id` is {id}, expected a whole number ≥ 0"),
                    ));
                }
                ids.push(id as u32);
            }
        }
    }
    Ok(PlyGaussians { rows, instance_ids: ids, dropped_sh_rest })
}

struct Body<'a> {
    path: &'a Path,
    bytes: &'a [u8],
    at: usize,
    format: Format,
}

impl Body<'_> {
    fn record(&mut self, element: &Element, index: usize, values: &mut [f64]) -> Result<(), PlyError> {
        let truncated =
            |what: &str| err(self.path, format!("the file ends inside {} {index} (`{what}`): truncated", element.name));
        match self.format {
            Format::Ascii => {
                for (p, property) in element.properties.iter().enumerate() {
                    let mut word = || -> Result<f64, PlyError> {
                        let rest = &self.bytes[self.at..];
                        let skip = rest.iter().take_while(|b| b.is_ascii_whitespace()).count();
                        let len = rest[skip..].iter().take_while(|b| !b.is_ascii_whitespace()).count();
                        if len == 0 {
                            return Err(truncated(property.name()));
                        }
                        let text = std::str::from_utf8(&rest[skip..skip + len]).unwrap_or("");
                        self.at += skip + len;
                        text.parse::<f64>().map_err(|_| {
                            err(
                                self.path,
                                format!(
                                    "{} {index}: `{}` is `{text}`, expected a number",
                                    element.name,
                                    property.name()
                                ),
                            )
                        })
                    };
                    match property {
                        Property::Scalar { .. } => values[p] = word()?,
                        Property::List { .. } => {
                            let n = word()?;
                            if !(0.0..=1e6).contains(&n) {
                                return Err(err(
                                    self.path,
                                    format!("{} {index}: list `{}` has length {n}", element.name, property.name()),
                                ));
                            }
                            for _ in 0..n as usize {
                                word()?;
                            }
                        }
                    }
                }
            }
            Format::Little | Format::Big => {
                for (p, property) in element.properties.iter().enumerate() {
                    match property {
                        Property::Scalar { kind, name } => {
                            let b = self.bytes.get(self.at..self.at + kind.size()).ok_or_else(|| truncated(name))?;
                            values[p] = kind.read(b, self.format);
                            self.at += kind.size();
                        }
                        Property::List { count, item, name } => {
                            let b = self.bytes.get(self.at..self.at + count.size()).ok_or_else(|| truncated(name))?;
                            let n = count.read(b, self.format);
                            self.at += count.size();
                            if !(0.0..=1e9).contains(&n) {
                                return Err(err(
                                    self.path,
                                    format!("{} {index}: list `{name}` has length {n}", element.name),
                                ));
                            }
                            let skip = n as usize * item.size();
                            if self.at + skip > self.bytes.len() {
                                return Err(truncated(name));
                            }
                            self.at += skip;
                        }
                    }
                }
            }
        }
        Ok(())
    }
}

/// Reads a PLY file from disk.
pub fn read_file(path: &Path) -> anyhow::Result<PlyGaussians> {
    let bytes = std::fs::read(path).map_err(|e| anyhow::anyhow!("reading {}: {e}", path.display()))?;
    Ok(read(path, &bytes)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rows() -> Vec<GaussianRow> {
        (0..5)
            .map(|i| {
                let f = i as f32;
                GaussianRow {
                    mean: [f, -f, 0.5 * f],
                    log_scale: [-4.0, -3.5, -3.0 + 0.1 * f],
                    rotation: [0.9, 0.1 * f, -0.2, 0.3],
                    sh0: [0.1, -0.2 * f, 1.0],
                    opacity_logit: 2.0 - f,
                }
            })
            .collect()
    }

    #[test]
    fn written_rows_read_back_bit_for_bit() {
        let ids = vec![0, 3, 3, 7, u32::MAX];
        let bytes = write(&rows(), &ids);
        let back = read(Path::new("g.ply"), &bytes).unwrap();
        assert_eq!(back.rows, rows());
        assert_eq!(back.instance_ids, Some(ids));
    }

    #[test]
    fn ascii_big_endian_other_orders_and_extra_properties() {
        // An ASCII file with the properties shuffled, doubles, no normals, a higher SH band and a face list.
        let text = "ply\nformat ascii 1.0\nelement vertex 2\nproperty double rot_0\nproperty float x\nproperty float y\n\
                    property float z\nproperty float f_dc_0\nproperty float f_dc_1\nproperty float f_dc_2\nproperty float f_rest_0\n\
                    property float opacity\nproperty float scale_0\nproperty float scale_1\nproperty float scale_2\n\
                    property float rot_1\nproperty float rot_2\nproperty float rot_3\nelement face 1\n\
                    property list uchar int vertex_indices\nend_header\n\
                    1 0 1 2 0.5 0.5 0.5 9 1 -3 -3 -3 0 0 0\n0.5 3 4 5 0 0 0 9 -1 -2 -2 -2 0.5 0.5 0.5\n3 0 1 1\n";
        let g = read(Path::new("a.ply"), text.as_bytes()).unwrap();
        assert_eq!(g.rows.len(), 2);
        assert_eq!(g.rows[0].mean, [0.0, 1.0, 2.0]);
        assert_eq!(g.rows[1].rotation, [0.5, 0.5, 0.5, 0.5]);
        assert_eq!(g.dropped_sh_rest, 1);
        assert_eq!(g.instance_ids, None);

        let mut big = String::from("ply\nformat binary_big_endian 1.0\nelement vertex 1\n");
        for name in INRIA_PROPERTIES {
            big.push_str(&format!("property float {name}\n"));
        }
        big.push_str("end_header\n");
        let mut bytes = big.into_bytes();
        for k in 0..17 {
            bytes.extend_from_slice(&(k as f32).to_be_bytes());
        }
        let g = read(Path::new("b.ply"), &bytes).unwrap();
        assert_eq!(g.rows[0].mean, [0.0, 1.0, 2.0]);
        assert_eq!(g.rows[0].rotation, [13.0, 14.0, 15.0, 16.0]);
    }

    #[test]
    fn bad_files_are_errors_naming_the_file_and_what_is_wrong() {
        let good = write(&rows(), &[1; 5]);
        let cases: Vec<(Vec<u8>, &str)> = vec![
            (b"solid cube\n".to_vec(), "not a PLY"),
            (good[..good.len() - 10].to_vec(), "truncated"),
            (String::from_utf8_lossy(&good).replacen("f_dc_0", "f_xx_0", 1).into_bytes(), "f_dc_0"),
            ({
                let end = good.windows(11).position(|w| w == b"end_header\n").unwrap() + 11;
                let header = String::from_utf8_lossy(&good[..end]).replacen("vertex 5", "vertex 99999999", 1);
                [header.as_bytes(), &good[end..end + 100]].concat()
            }, "vertices"),
            (b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\nproperty uchar red\nend_header\n".to_vec(), "red"),
        ];
        for (bytes, expect) in cases {
            let e = read(Path::new("scene.ply"), &bytes).unwrap_err().to_string();
            assert!(e.contains("scene.ply") && e.contains(expect), "{e}");
        }
        let mut nan = good.clone();
        let at = nan.len() - 72;
        nan[at..at + 4].copy_from_slice(&f32::NAN.to_le_bytes());
        let e = read(Path::new("scene.ply"), &nan).unwrap_err().to_string();
        assert!(e.contains("vertex 4") && e.contains("`x`"), "{e}");
    }
}
