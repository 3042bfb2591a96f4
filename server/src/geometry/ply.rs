//! PLY point clouds: read and write ascii and binary_little_endian vertices with optional normals
//! (nx, ny, nz) and colours (uchar red, green, blue); faces and unknown properties are skipped.

use std::io::{BufRead, BufReader, Write};
use std::path::Path;

use super::cloud::PointCloud;
use crate::error::{Error, Result};
use crate::math::{Point3, Vec3};

/// Encoding of the body.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlyFormat {
    /// Human-readable.
    Ascii,
    /// Compact, little-endian.
    BinaryLittleEndian,
}

/// A PLY property's scalar type; shared with the mesh reader in `dataset::ply`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Scalar {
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
    pub(crate) fn parse(s: &str) -> Option<Self> {
        Some(match s {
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

    pub(crate) fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::F64 => 8,
        }
    }

    pub(crate) fn read_le(self, b: &[u8]) -> f64 {
        match self {
            Scalar::I8 => b[0] as i8 as f64,
            Scalar::U8 => b[0] as f64,
            Scalar::I16 => i16::from_le_bytes([b[0], b[1]]) as f64,
            Scalar::U16 => u16::from_le_bytes([b[0], b[1]]) as f64,
            Scalar::I32 => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            Scalar::U32 => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            Scalar::F32 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            Scalar::F64 => f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]),
        }
    }
}

struct Element {
    name: String,
    count: usize,
    /// (name, type); list properties make the element unreadable unless it comes after the vertices.
    props: Vec<(String, Scalar)>,
    has_list: bool,
}

fn bad(reason: impl Into<String>) -> Error {
    Error::invalid("ply", reason)
}

/// Most vertices reserved up front: a header's count alone never sizes an allocation.
const MAX_PREALLOCATED_VERTICES: usize = 1 << 20;

/// Reads one line; a read error (such as bytes that are not UTF-8) is the file's fault.
fn read_line<R: BufRead>(r: &mut R, line: &mut String) -> Result<usize> {
    r.read_line(line)
        .map_err(|e| bad(format!("unreadable line: {e}")))
}

/// Reads a PLY file's vertices.
pub fn read_ply(path: &Path) -> Result<PointCloud> {
    let f = std::fs::File::open(path)
        .map_err(|e| Error::invalid("ply", format!("cannot open {}: {e}", path.display())))?;
    read_ply_from(BufReader::new(f))
}

/// Reads PLY vertices from any buffered reader.
pub fn read_ply_from<R: BufRead>(mut r: R) -> Result<PointCloud> {
    let mut line = String::new();
    let next = |r: &mut R, line: &mut String| -> Result<()> {
        line.clear();
        if read_line(r, line)? == 0 {
            return Err(bad("header ended early"));
        }
        Ok(())
    };
    next(&mut r, &mut line)?;
    if line.trim() != "ply" {
        return Err(bad("missing 'ply' magic"));
    }
    let mut format = None;
    let mut elements: Vec<Element> = Vec::new();
    loop {
        next(&mut r, &mut line)?;
        let t: Vec<&str> = line.split_whitespace().collect();
        match t.as_slice() {
            ["format", "ascii", _] => format = Some(PlyFormat::Ascii),
            ["format", "binary_little_endian", _] => format = Some(PlyFormat::BinaryLittleEndian),
            ["format", other, ..] => return Err(bad(format!("unsupported format {other}"))),
            ["element", name, count] => elements.push(Element {
                name: name.to_string(),
                count: count.parse().map_err(|_| bad("bad element count"))?,
                props: Vec::new(),
                has_list: false,
            }),
            ["property", "list", ..] => {
                elements
                    .last_mut()
                    .ok_or_else(|| bad("property before element"))?
                    .has_list = true
            }
            ["property", ty, name] => {
                let s = Scalar::parse(ty).ok_or_else(|| bad(format!("unknown type {ty}")))?;
                elements
                    .last_mut()
                    .ok_or_else(|| bad("property before element"))?
                    .props
                    .push((name.to_string(), s));
            }
            ["end_header"] => break,
            _ => {} // comment, obj_info
        }
    }
    let format = format.ok_or_else(|| bad("no format line"))?;
    let vi = elements
        .iter()
        .position(|e| e.name == "vertex")
        .ok_or_else(|| bad("no vertex element"))?;
    if elements[..=vi].iter().any(|e| e.has_list) {
        return Err(bad(
            "list properties before or in the vertex element are not supported",
        ));
    }
    let find = |n: &str| elements[vi].props.iter().position(|(p, _)| p == n);
    let (ix, iy, iz) = match (find("x"), find("y"), find("z")) {
        (Some(a), Some(b), Some(c)) => (a, b, c),
        _ => return Err(bad("vertex element lacks x, y or z")),
    };
    let normals_at = match (find("nx"), find("ny"), find("nz")) {
        (Some(a), Some(b), Some(c)) => Some([a, b, c]),
        _ => None,
    };
    let colors_at = match (find("red"), find("green"), find("blue")) {
        (Some(a), Some(b), Some(c)) => Some([a, b, c]),
        _ => None,
    };
    let nprops = elements[vi].props.len();
    let mut values = vec![0f64; nprops];
    let reserve = elements[vi].count.min(MAX_PREALLOCATED_VERTICES);
    let mut cloud = PointCloud {
        points: Vec::with_capacity(reserve),
        normals: normals_at.map(|_| Vec::with_capacity(reserve)),
        colors: colors_at.map(|_| Vec::with_capacity(reserve)),
    };
    let mut body = String::new();
    let mut raw = Vec::new();
    // Skip non-vertex elements that precede the vertices.
    for e in &elements[..vi] {
        let n: usize = e.props.iter().map(|p| p.1.size()).sum();
        if format == PlyFormat::BinaryLittleEndian && n == 0 {
            // Rows without properties hold no bytes, however many the header claims.
            continue;
        }
        for k in 0..e.count {
            match format {
                PlyFormat::Ascii => {
                    body.clear();
                    if read_line(&mut r, &mut body)? == 0 {
                        return Err(bad(format!("file ends at {} {k}", e.name)));
                    }
                }
                PlyFormat::BinaryLittleEndian => {
                    raw.resize(n, 0);
                    r.read_exact(&mut raw).map_err(|_| bad("file truncated"))?;
                }
            }
        }
    }
    let row: usize = elements[vi].props.iter().map(|p| p.1.size()).sum();
    raw.resize(row, 0);
    for i in 0..elements[vi].count {
        match format {
            PlyFormat::Ascii => {
                body.clear();
                if read_line(&mut r, &mut body)? == 0 {
                    return Err(bad(format!("file ends at vertex {i}")));
                }
                let mut it = body.split_whitespace();
                for v in values.iter_mut() {
                    *v = it
                        .next()
                        .and_then(|s| s.parse().ok())
                        .ok_or_else(|| bad(format!("vertex {i}: bad or missing value")))?;
                }
            }
            PlyFormat::BinaryLittleEndian => {
                r.read_exact(&mut raw)
                    .map_err(|_| bad(format!("file ends at vertex {i}")))?;
                let mut off = 0;
                for (v, (_, ty)) in values.iter_mut().zip(&elements[vi].props) {
                    *v = ty.read_le(&raw[off..]);
                    off += ty.size();
                }
            }
        }
        cloud.points.push(Point3::new(
            values[ix] as f32,
            values[iy] as f32,
            values[iz] as f32,
        ));
        if let (Some(n), Some(a)) = (cloud.normals.as_mut(), normals_at) {
            n.push(Vec3::new(
                values[a[0]] as f32,
                values[a[1]] as f32,
                values[a[2]] as f32,
            ));
        }
        if let (Some(c), Some(a)) = (cloud.colors.as_mut(), colors_at) {
            let ch = |k: usize| values[a[k]].clamp(0.0, 255.0) as u8;
            c.push([ch(0), ch(1), ch(2)]);
        }
    }
    Ok(cloud)
}

/// Writes a cloud (with its normals and colours, when present).
pub fn write_ply(path: &Path, cloud: &PointCloud, format: PlyFormat) -> Result<()> {
    let f = std::fs::File::create(path)
        .map_err(|e| Error::invalid("ply", format!("cannot create {}: {e}", path.display())))?;
    let mut w = std::io::BufWriter::new(f);
    write_ply_to(&mut w, cloud, format)?;
    w.flush()?;
    Ok(())
}

/// Writes PLY to any writer.
pub fn write_ply_to<W: Write>(w: &mut W, cloud: &PointCloud, format: PlyFormat) -> Result<()> {
    cloud.validate("cloud")?;
    let fmt = match format {
        PlyFormat::Ascii => "ascii",
        PlyFormat::BinaryLittleEndian => "binary_little_endian",
    };
    writeln!(w, "ply\nformat {fmt} 1.0\ncomment sa6d")?;
    writeln!(w, "element vertex {}", cloud.len())?;
    writeln!(w, "property float x\nproperty float y\nproperty float z")?;
    if cloud.normals.is_some() {
        writeln!(w, "property float nx\nproperty float ny\nproperty float nz")?;
    }
    if cloud.colors.is_some() {
        writeln!(
            w,
            "property uchar red\nproperty uchar green\nproperty uchar blue"
        )?;
    }
    writeln!(w, "end_header")?;
    for i in 0..cloud.len() {
        let p = cloud.points[i];
        let n = cloud.normals.as_ref().map(|n| n[i]);
        let c = cloud.colors.as_ref().map(|c| c[i]);
        match format {
            PlyFormat::Ascii => {
                write!(w, "{} {} {}", p.x, p.y, p.z)?;
                if let Some(n) = n {
                    write!(w, " {} {} {}", n.x, n.y, n.z)?;
                }
                if let Some(c) = c {
                    write!(w, " {} {} {}", c[0], c[1], c[2])?;
                }
                writeln!(w)?;
            }
            PlyFormat::BinaryLittleEndian => {
                for v in [p.x, p.y, p.z] {
                    w.write_all(&v.to_le_bytes())?;
                }
                if let Some(n) = n {
                    for v in [n.x, n.y, n.z] {
                        w.write_all(&v.to_le_bytes())?;
                    }
                }
                if let Some(c) = c {
                    w.write_all(&c)?;
                }
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> PointCloud {
        PointCloud {
            points: vec![Point3::new(0.1, -0.2, 0.3), Point3::new(1.5, 2.25, -3.0)],
            normals: Some(vec![Vec3::z(), Vec3::x()]),
            colors: Some(vec![[1, 2, 3], [250, 128, 0]]),
        }
    }

    #[test]
    fn round_trips_both_formats() {
        for f in [PlyFormat::Ascii, PlyFormat::BinaryLittleEndian] {
            let mut buf = Vec::new();
            write_ply_to(&mut buf, &sample(), f).unwrap();
            let back = read_ply_from(std::io::Cursor::new(buf)).unwrap();
            assert_eq!(back, sample(), "{f:?}");
        }
    }

    #[test]
    fn reads_doubles_and_skips_faces_and_extra_properties() {
        let mut buf = b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty double x\nproperty double y\nproperty double z\nproperty float intensity\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n".to_vec();
        for v in [1.0f64, 2.0, 3.0] {
            buf.extend(v.to_le_bytes());
        }
        buf.extend(7f32.to_le_bytes());
        buf.extend([3u8, 0, 0, 0, 0]);
        let c = read_ply_from(std::io::Cursor::new(buf)).unwrap();
        assert_eq!(c.points, vec![Point3::new(1.0, 2.0, 3.0)]);
        assert!(c.normals.is_none() && c.colors.is_none());
    }

    #[test]
    fn malformed_files_are_errors() {
        assert!(read_ply_from(std::io::Cursor::new(b"hello".to_vec())).is_err());
        let trunc = b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n";
        assert!(read_ply_from(std::io::Cursor::new(trunc.to_vec())).is_err());
        let noz = b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n1 2\n";
        assert!(read_ply_from(std::io::Cursor::new(noz.to_vec())).is_err());
    }

    #[test]
    fn header_counts_never_size_an_allocation_or_a_loop() {
        let read = |b: &[u8]| read_ply_from(std::io::Cursor::new(b.to_vec()));
        let huge = b"ply\nformat binary_little_endian 1.0\nelement vertex 4294967296\nproperty float x\nproperty float y\nproperty float z\nend_header\n";
        assert!(read(huge).unwrap_err().to_string().contains("file ends"));
        let started = std::time::Instant::now();
        let ascii_eof = b"ply\nformat ascii 1.0\nelement camera 18446744073709551615\nproperty float f\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n";
        assert!(read(ascii_eof)
            .unwrap_err()
            .to_string()
            .contains("file ends at camera"));
        let empty_rows = b"ply\nformat binary_little_endian 1.0\nelement nothing 18446744073709551615\nelement vertex 1\nproperty uchar x\nproperty uchar y\nproperty uchar z\nend_header\n\x01\x02\x03";
        assert_eq!(
            read(empty_rows).unwrap().points,
            vec![Point3::new(1.0, 2.0, 3.0)]
        );
        assert!(started.elapsed() < std::time::Duration::from_secs(1));
    }

    #[test]
    fn a_header_that_is_not_utf8_is_invalid_input() {
        let e = read_ply_from(std::io::Cursor::new(b"ply\n\xff\xfe\n".to_vec())).unwrap_err();
        assert!(matches!(e, Error::InvalidInput { .. }), "{e}");
    }
}
