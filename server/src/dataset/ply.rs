//! PLY meshes (ASCII and binary), the format of BOP `models/obj_*.ply`: vertices in mm, triangle
//! faces, optional per-vertex colours, normals and texture coordinates.

use std::io::Write;
use std::path::Path;

use crate::error::{Error, Result};
use crate::geometry::ply::Scalar;
use crate::math::{Point3, Vec3};

/// A triangle mesh as stored in a dataset's `models/` folder (units of the file, mm for BOP).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ModelMesh {
    /// Vertex positions in the object frame, mm.
    pub vertices_mm: Vec<Point3>,
    /// Triangles as indices into `vertices_mm` (polygons are fan-triangulated on read).
    pub faces: Vec<[u32; 3]>,
    /// Per-vertex 8-bit RGB, when the file has `red green blue`.
    pub colors: Option<Vec<[u8; 3]>>,
    /// Per-vertex normals, when the file has `nx ny nz`.
    pub normals: Option<Vec<Vec3>>,
    /// Per-vertex texture coordinates, when the file has `texture_u/v` (or `s/t`).
    pub uvs: Option<Vec<[f32; 2]>>,
}

impl ModelMesh {
    /// Axis-aligned bounds (min, max) of the vertices; `None` for an empty mesh.
    pub fn bounds_mm(&self) -> Option<(Point3, Point3)> {
        let first = *self.vertices_mm.first()?;
        Some(
            self.vertices_mm
                .iter()
                .fold((first, first), |(lo, hi), p| (lo.inf(p), hi.sup(p))),
        )
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Format {
    Ascii,
    BinaryLe,
    BinaryBe,
}

#[derive(Debug, Clone)]
enum Property {
    Scalar {
        name: String,
        ty: Scalar,
    },
    List {
        name: String,
        count: Scalar,
        item: Scalar,
    },
}

#[derive(Debug, Clone)]
struct Element {
    name: String,
    count: usize,
    props: Vec<Property>,
}

/// Reads values one by one from the body, whatever the encoding.
struct Reader<'a> {
    format: Format,
    bytes: &'a [u8],
    pos: usize,
    tokens: std::str::SplitAsciiWhitespace<'a>,
}

impl Reader<'_> {
    fn read(&mut self, ty: Scalar) -> Result<f64> {
        if self.format == Format::Ascii {
            let tok = self
                .tokens
                .next()
                .ok_or_else(|| Error::invalid("ply", "body ends early"))?;
            return tok
                .parse::<f64>()
                .map_err(|_| Error::invalid("ply", format!("not a number: {tok:?}")));
        }
        let n = ty.size();
        let b = self
            .bytes
            .get(self.pos..self.pos + n)
            .ok_or_else(|| Error::invalid("ply", "body ends early"))?;
        self.pos += n;
        let mut a = [0u8; 8];
        a[..n].copy_from_slice(b);
        if self.format == Format::BinaryBe {
            a[..n].reverse();
        }
        Ok(ty.read_le(&a))
    }

    /// `count` capped by the bytes left: every row takes at least one, so a header's count
    /// never sizes an allocation larger than the file.
    fn capacity_for(&self, count: usize) -> usize {
        count.min(self.bytes.len().saturating_sub(self.pos))
    }
}

/// Reads a PLY file from disk.
pub fn read_ply(path: &Path) -> Result<ModelMesh> {
    let bytes =
        std::fs::read(path).map_err(|e| Error::NotFound(format!("{}: {e}", path.display())))?;
    parse_ply(&bytes).map_err(|e| match e {
        Error::InvalidInput { field, reason } => Error::InvalidInput {
            field: format!("{} ({field})", path.display()),
            reason,
        },
        other => other,
    })
}

/// Parses PLY bytes (ASCII, binary little- or big-endian).
pub fn parse_ply(bytes: &[u8]) -> Result<ModelMesh> {
    let header_end = find_header_end(bytes)?;
    let header = std::str::from_utf8(&bytes[..header_end])
        .map_err(|_| Error::invalid("ply", "header is not UTF-8"))?;
    let mut lines = header.lines();
    if lines.next().map(str::trim) != Some("ply") {
        return Err(Error::invalid("ply", "missing the 'ply' magic line"));
    }
    let mut format = None;
    let mut elements: Vec<Element> = Vec::new();
    for line in lines {
        let words: Vec<&str> = line.split_whitespace().collect();
        match words.as_slice() {
            ["format", f, _] => {
                format = Some(match *f {
                    "ascii" => Format::Ascii,
                    "binary_little_endian" => Format::BinaryLe,
                    "binary_big_endian" => Format::BinaryBe,
                    other => return Err(Error::invalid("ply.format", format!("unknown {other}"))),
                })
            }
            ["element", name, count] => elements.push(Element {
                name: name.to_string(),
                count: count
                    .parse()
                    .map_err(|_| Error::invalid("ply.element", format!("bad count {count}")))?,
                props: Vec::new(),
            }),
            ["property", "list", c, i, name] => {
                let el = elements
                    .last_mut()
                    .ok_or_else(|| Error::invalid("ply.property", "before any element"))?;
                let bad = || Error::invalid("ply.property", format!("bad list types in {line:?}"));
                el.props.push(Property::List {
                    name: name.to_string(),
                    count: Scalar::parse(c).ok_or_else(bad)?,
                    item: Scalar::parse(i).ok_or_else(bad)?,
                });
            }
            ["property", ty, name] => {
                let el = elements
                    .last_mut()
                    .ok_or_else(|| Error::invalid("ply.property", "before any element"))?;
                el.props.push(Property::Scalar {
                    name: name.to_string(),
                    ty: Scalar::parse(ty).ok_or_else(|| {
                        Error::invalid("ply.property", format!("unknown type {ty}"))
                    })?,
                });
            }
            _ => {} // comments, obj_info, end_header
        }
    }
    let format = format.ok_or_else(|| Error::invalid("ply.format", "missing"))?;
    let body = &bytes[header_end..];
    let text = if format == Format::Ascii {
        std::str::from_utf8(body).map_err(|_| Error::invalid("ply", "ASCII body is not UTF-8"))?
    } else {
        ""
    };
    let mut rd = Reader {
        format,
        bytes: body,
        pos: 0,
        tokens: text.split_ascii_whitespace(),
    };
    let mut mesh = ModelMesh::default();
    for (k, el) in elements.iter().enumerate() {
        // A second vertex element would leave colours, normals and uvs shorter than the vertices.
        if el.name == "vertex" && elements[..k].iter().any(|e| e.name == "vertex") {
            return Err(Error::invalid("ply.element", "vertex appears twice"));
        }
        match el.name.as_str() {
            "vertex" => read_vertices(&mut rd, el, &mut mesh)?,
            "face" => read_faces(&mut rd, el, &mut mesh)?,
            _ => skip_element(&mut rd, el)?,
        }
    }
    let n = mesh.vertices_mm.len() as u32;
    if let Some(bad) = mesh.faces.iter().flatten().find(|&&i| i >= n) {
        return Err(Error::invalid(
            "ply.face",
            format!("vertex index {bad} out of range ({n} vertices)"),
        ));
    }
    Ok(mesh)
}

fn find_header_end(bytes: &[u8]) -> Result<usize> {
    let key = b"end_header";
    let at = bytes
        .windows(key.len())
        .position(|w| w == key)
        .ok_or_else(|| Error::invalid("ply", "no end_header"))?;
    let mut end = at + key.len();
    // The header ends with "\n" or "\r\n".
    while end < bytes.len() && (bytes[end] == b'\r' || bytes[end] == b'\n') {
        end += 1;
        if bytes[end - 1] == b'\n' {
            break;
        }
    }
    Ok(end)
}

fn read_vertices(rd: &mut Reader, el: &Element, mesh: &mut ModelMesh) -> Result<()> {
    let idx = |names: &[&str]| {
        el.props.iter().position(
            |p| matches!(p, Property::Scalar { name, .. } if names.contains(&name.as_str())),
        )
    };
    let (ix, iy, iz) = match (idx(&["x"]), idx(&["y"]), idx(&["z"])) {
        (Some(a), Some(b), Some(c)) => (a, b, c),
        _ => return Err(Error::invalid("ply.vertex", "needs x, y and z")),
    };
    let colour = (
        idx(&["red", "r"]),
        idx(&["green", "g"]),
        idx(&["blue", "b"]),
    );
    let normal = (idx(&["nx"]), idx(&["ny"]), idx(&["nz"]));
    let uv = (
        idx(&["texture_u", "u", "s", "texture_s"]),
        idx(&["texture_v", "v", "t", "texture_t"]),
    );
    let mut values = vec![0.0f64; el.props.len()];
    let mut colors = Vec::new();
    let mut normals = Vec::new();
    let mut uvs = Vec::new();
    mesh.vertices_mm.reserve(rd.capacity_for(el.count));
    for _ in 0..el.count {
        for (k, p) in el.props.iter().enumerate() {
            values[k] = match p {
                Property::Scalar { ty, .. } => rd.read(*ty)?,
                Property::List { count, item, .. } => {
                    let n = rd.read(*count)? as usize;
                    for _ in 0..n {
                        rd.read(*item)?;
                    }
                    0.0
                }
            };
        }
        let p = Point3::new(values[ix] as f32, values[iy] as f32, values[iz] as f32);
        if !(p.x.is_finite() && p.y.is_finite() && p.z.is_finite()) {
            return Err(Error::invalid("ply.vertex", "non-finite coordinate"));
        }
        mesh.vertices_mm.push(p);
        if let (Some(r), Some(g), Some(b)) = colour {
            colors.push([values[r] as u8, values[g] as u8, values[b] as u8]);
        }
        if let (Some(a), Some(b), Some(c)) = normal {
            normals.push(Vec3::new(
                values[a] as f32,
                values[b] as f32,
                values[c] as f32,
            ));
        }
        if let (Some(u), Some(v)) = uv {
            uvs.push([values[u] as f32, values[v] as f32]);
        }
    }
    mesh.colors = (!colors.is_empty()).then_some(colors);
    mesh.normals = (!normals.is_empty()).then_some(normals);
    mesh.uvs = (!uvs.is_empty()).then_some(uvs);
    Ok(())
}

fn read_faces(rd: &mut Reader, el: &Element, mesh: &mut ModelMesh) -> Result<()> {
    if el.props.is_empty() {
        return Ok(());
    }
    mesh.faces.reserve(rd.capacity_for(el.count));
    let mut poly = Vec::new();
    for _ in 0..el.count {
        for p in &el.props {
            match p {
                Property::List {
                    name, count, item, ..
                } if name == "vertex_indices" || name == "vertex_index" => {
                    let n = rd.read(*count)? as usize;
                    poly.clear();
                    for _ in 0..n {
                        let v = rd.read(*item)?;
                        if v < 0.0 {
                            return Err(Error::invalid("ply.face", "negative vertex index"));
                        }
                        poly.push(v as u32);
                    }
                    for k in 2..poly.len() {
                        mesh.faces.push([poly[0], poly[k - 1], poly[k]]);
                    }
                }
                Property::List { count, item, .. } => {
                    let n = rd.read(*count)? as usize;
                    for _ in 0..n {
                        rd.read(*item)?;
                    }
                }
                Property::Scalar { ty, .. } => {
                    rd.read(*ty)?;
                }
            }
        }
    }
    Ok(())
}

fn skip_element(rd: &mut Reader, el: &Element) -> Result<()> {
    // Rows without properties hold no bytes, however many the header claims.
    if el.props.is_empty() {
        return Ok(());
    }
    for _ in 0..el.count {
        for p in &el.props {
            match p {
                Property::Scalar { ty, .. } => {
                    rd.read(*ty)?;
                }
                Property::List { count, item, .. } => {
                    let n = rd.read(*count)? as usize;
                    for _ in 0..n {
                        rd.read(*item)?;
                    }
                }
            }
        }
    }
    Ok(())
}

/// Writes a binary little-endian PLY (positions, normals and colours when present).
pub fn write_ply(path: &Path, mesh: &ModelMesh) -> Result<()> {
    let mut out = Vec::with_capacity(64 + mesh.vertices_mm.len() * 27 + mesh.faces.len() * 13);
    writeln!(
        out,
        "ply\nformat binary_little_endian 1.0\ncomment written by sa6d"
    )?;
    writeln!(out, "element vertex {}", mesh.vertices_mm.len())?;
    writeln!(out, "property float x\nproperty float y\nproperty float z")?;
    if mesh.normals.is_some() {
        writeln!(
            out,
            "property float nx\nproperty float ny\nproperty float nz"
        )?;
    }
    if mesh.colors.is_some() {
        writeln!(
            out,
            "property uchar red\nproperty uchar green\nproperty uchar blue"
        )?;
    }
    writeln!(out, "element face {}", mesh.faces.len())?;
    writeln!(out, "property list uchar int vertex_indices\nend_header")?;
    for (i, p) in mesh.vertices_mm.iter().enumerate() {
        for c in [p.x, p.y, p.z] {
            out.extend_from_slice(&c.to_le_bytes());
        }
        if let Some(n) = &mesh.normals {
            for c in [n[i].x, n[i].y, n[i].z] {
                out.extend_from_slice(&c.to_le_bytes());
            }
        }
        if let Some(c) = &mesh.colors {
            out.extend_from_slice(&c[i]);
        }
    }
    for f in &mesh.faces {
        out.push(3);
        for i in f {
            out.extend_from_slice(&(*i as i32).to_le_bytes());
        }
    }
    std::fs::write(path, out)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ascii_quad_is_fan_triangulated_with_colours() {
        let text = "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\n\
                    property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n\
                    element face 1\nproperty list uchar int vertex_indices\nend_header\n\
                    0 0 0 255 0 0\n1 0 0 0 255 0\n1 1 0 0 0 255\n0 1 0 9 9 9\n4 0 1 2 3\n";
        let m = parse_ply(text.as_bytes()).unwrap();
        assert_eq!(m.vertices_mm.len(), 4);
        assert_eq!(m.faces, vec![[0, 1, 2], [0, 2, 3]]);
        assert_eq!(m.colors.as_ref().unwrap()[1], [0, 255, 0]);
    }

    #[test]
    fn binary_round_trip() {
        let mesh = ModelMesh {
            vertices_mm: vec![
                Point3::new(1.0, 2.0, 3.0),
                Point3::new(-4.0, 5.5, 6.0),
                Point3::new(7.0, 8.0, -9.25),
            ],
            faces: vec![[0, 1, 2]],
            colors: Some(vec![[1, 2, 3], [4, 5, 6], [7, 8, 9]]),
            normals: Some(vec![Vec3::z(), Vec3::x(), Vec3::y()]),
            uvs: None,
        };
        let dir = std::env::temp_dir().join(format!("sa6d-ply-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("m.ply");
        write_ply(&path, &mesh).unwrap();
        assert_eq!(read_ply(&path).unwrap(), mesh);
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn bad_index_is_rejected() {
        let text = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n\
                    property float z\nelement face 1\nproperty list uchar int vertex_indices\n\
                    end_header\n0 0 0\n3 0 1 2\n";
        let err = parse_ply(text.as_bytes()).unwrap_err();
        assert!(err.to_string().contains("out of range"), "{err}");
    }

    #[test]
    fn header_counts_never_size_an_allocation_or_a_loop() {
        let huge = "ply\nformat binary_little_endian 1.0\nelement vertex 18446744073709551615\n\
                    property float x\nproperty float y\nproperty float z\nend_header\n";
        let err = parse_ply(huge.as_bytes()).unwrap_err();
        assert!(err.to_string().contains("ends early"), "{err}");
        let empty_rows = "ply\nformat ascii 1.0\nelement nothing 18446744073709551615\n\
                          element face 18446744073709551615\nend_header\n";
        let started = std::time::Instant::now();
        assert_eq!(
            parse_ply(empty_rows.as_bytes()).unwrap(),
            ModelMesh::default()
        );
        assert!(started.elapsed() < std::time::Duration::from_secs(1));
    }

    #[test]
    fn a_second_vertex_element_is_rejected() {
        let text = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n\
                    property float z\nproperty uchar red\nproperty uchar green\n\
                    property uchar blue\nelement vertex 1\nproperty float x\nproperty float y\n\
                    property float z\nend_header\n0 0 0 1 2 3\n1 1 1\n";
        let err = parse_ply(text.as_bytes()).unwrap_err();
        assert!(err.to_string().contains("vertex appears twice"), "{err}");
    }
}
