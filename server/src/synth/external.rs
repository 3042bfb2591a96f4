//! Meshes from files: Wavefront OBJ (+ MTL with `Kd` and `map_Kd` texture, UV mapped) and PLY
//! (vertex colours), scaled to mm by a caller-given factor and centred on their bounding box.

use std::collections::HashMap;
use std::f32::consts::FRAC_PI_2;
use std::path::Path;
use std::sync::Arc;

use nalgebra::UnitQuaternion;

use crate::dataset::ply::read_ply;
use crate::error::{Error, Result};
use crate::math::{Point3, Vec3};
use crate::synth::mesh::{Material, Mesh, ObjectKind, ObjectModel, Symmetry, Texture};

/// Loads an OBJ or PLY file as an object; `scale` converts file units to mm (1000 for metres).
/// Its +z is taken as up; lying on its sides is allowed as well.
pub fn load_mesh_object(path: &Path, scale: f32, name: String) -> Result<ObjectModel> {
    if !scale.is_finite() || scale <= 0.0 {
        return Err(Error::invalid(
            "mesh_scale",
            format!("must be > 0, got {scale}"),
        ));
    }
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase)
        .unwrap_or_default();
    let mut parts = match ext.as_str() {
        "obj" => load_obj(path)?,
        "ply" => vec![ply_part(path)?],
        _ => {
            return Err(Error::invalid(
                "mesh",
                format!("{}: only .obj and .ply are supported", path.display()),
            ))
        }
    };
    parts.retain(|m| !m.faces.is_empty());
    if parts.is_empty() {
        return Err(Error::invalid(
            "mesh",
            format!("{}: no faces", path.display()),
        ));
    }
    for m in &mut parts {
        m.transform(
            Vec3::repeat(scale),
            &UnitQuaternion::identity(),
            Vec3::zeros(),
        );
    }
    let mut model = ObjectModel {
        name,
        kind: ObjectKind::External,
        parts,
        rests: vec![
            UnitQuaternion::identity(),
            UnitQuaternion::from_axis_angle(&Vec3::x_axis(), FRAC_PI_2),
            UnitQuaternion::from_axis_angle(&Vec3::y_axis(), FRAC_PI_2),
        ],
        symmetry: Symmetry::None,
    };
    model.recentre();
    model.symmetry = detected_symmetry(&model);
    Ok(model)
}

/// Spacing of the surface samples the symmetry of a loaded mesh is judged on, metres.
const SYMMETRY_SAMPLE_M: f32 = 0.003;

/// The symmetry of a loaded mesh as [`crate::geometry::symmetry::detect`] finds it on its
/// sampled surface (colours from vertex colours, texture and albedo): a scan of a plain can is
/// continuous about its axis, a plain box has half turns, a printed one has none. What the
/// dataset's `models_info.json` must say for ADD-S to score the object fairly.
fn detected_symmetry(model: &ObjectModel) -> Symmetry {
    use crate::geometry::symmetry::{detect, SymmetryClass};
    let (mut points, mut normals, mut colors) = (Vec::new(), Vec::new(), Vec::new());
    for m in &model.parts {
        sample_surface(
            m,
            SYMMETRY_SAMPLE_M * 1e3 / 2.0,
            &mut points,
            &mut normals,
            &mut colors,
        );
    }
    let cloud = crate::geometry::cloud::PointCloud {
        points,
        normals: Some(normals),
        colors: Some(colors),
    };
    let Ok(down) = crate::geometry::cloud::voxel_downsample(&cloud, SYMMETRY_SAMPLE_M) else {
        return Symmetry::None;
    };
    let Some(normals) = down.normals.as_deref() else {
        return Symmetry::None;
    };
    let s = detect(
        &down.points,
        normals,
        down.colors.as_deref(),
        SYMMETRY_SAMPLE_M,
    );
    match s.class {
        SymmetryClass::Continuous => Symmetry::Continuous {
            axis: s.axis_dir,
            offset_mm: s.axis_point.coords * 1e3,
        },
        SymmetryClass::Discrete => Symmetry::Discrete(vec![UnitQuaternion::from_axis_angle(
            &nalgebra::Unit::new_normalize(s.axis_dir),
            std::f32::consts::PI,
        )]),
        SymmetryClass::None | SymmetryClass::TextureFixed => Symmetry::None,
    }
}

/// Appends points on every triangle of `mesh` (object frame, metres) about `step_mm` apart,
/// with interpolated normals and their colours (albedo × texture × vertex colour, 8-bit).
fn sample_surface(
    mesh: &Mesh,
    step_mm: f32,
    points: &mut Vec<Point3>,
    normals: &mut Vec<Vec3>,
    colors: &mut Vec<[u8; 3]>,
) {
    if mesh.normals.len() != mesh.positions.len() {
        return;
    }
    for f in &mesh.faces {
        let [a, b, c] = f.map(|i| i as usize);
        let (pa, pb, pc) = (mesh.positions[a], mesh.positions[b], mesh.positions[c]);
        let longest = (pb - pa).norm().max((pc - pb).norm()).max((pa - pc).norm());
        let n = ((longest / step_mm).ceil() as usize).clamp(1, 200);
        for i in 0..=n {
            for j in 0..=(n - i) {
                let (u, v) = (i as f32 / n as f32, j as f32 / n as f32);
                let w = 1.0 - u - v;
                let p = pa.coords * w + pb.coords * u + pc.coords * v;
                let nrm = mesh.normals[a] * w + mesh.normals[b] * u + mesh.normals[c] * v;
                let mut col = mesh.material.albedo;
                if let Some(t) = &mesh.material.texture {
                    let uv = |k: usize| mesh.uvs[k];
                    let tu = uv(a)[0] * w + uv(b)[0] * u + uv(c)[0] * v;
                    let tv = uv(a)[1] * w + uv(b)[1] * u + uv(c)[1] * v;
                    let tc = t.sample(tu, tv);
                    col = [col[0] * tc[0], col[1] * tc[1], col[2] * tc[2]];
                }
                if !mesh.colors.is_empty() {
                    let vc = |k: usize| mesh.colors[k];
                    for (ch, x) in col.iter_mut().enumerate() {
                        *x *= vc(a)[ch] * w + vc(b)[ch] * u + vc(c)[ch] * v;
                    }
                }
                points.push(Point3::from(p * 1e-3));
                normals.push(nrm.try_normalize(1e-9).unwrap_or(Vec3::z()));
                colors.push(col.map(|x| (x.clamp(0.0, 1.0) * 255.0).round() as u8));
            }
        }
    }
}

fn ply_part(path: &Path) -> Result<Mesh> {
    let ply = read_ply(path)?;
    let mut m = Mesh::new(Material::plain([1.0; 3]));
    m.double_sided = true; // winding of outside meshes is not trusted
    m.positions = ply.vertices_mm.clone();
    m.uvs = ply
        .uvs
        .clone()
        .unwrap_or_else(|| vec![[0.0; 2]; ply.vertices_mm.len()]);
    m.faces = ply.faces.clone();
    match &ply.colors {
        Some(c) => m.colors = c.iter().map(|c| c.map(|v| v as f32 / 255.0)).collect(),
        None => m.material.albedo = [0.7; 3],
    }
    match ply.normals {
        Some(n) => {
            m.normals = n
                .iter()
                .map(|n| n.try_normalize(1e-12).unwrap_or(Vec3::z()))
                .collect()
        }
        None => m.smooth_normals(),
    }
    Ok(m)
}

#[derive(Default)]
struct MtlEntry {
    kd: Option<[f32; 3]>,
    map_kd: Option<String>,
    ks: Option<f32>,
    ns: Option<f32>,
}

fn parse_mtl(path: &Path) -> Result<HashMap<String, MtlEntry>> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| Error::NotFound(format!("{}: {e}", path.display())))?;
    let mut out: HashMap<String, MtlEntry> = HashMap::new();
    let mut cur: Option<String> = None;
    for line in text.lines() {
        let mut w = line.split_whitespace();
        let Some(key) = w.next() else { continue };
        let rest: Vec<&str> = w.collect();
        let nums = |r: &[&str]| -> Vec<f32> { r.iter().filter_map(|s| s.parse().ok()).collect() };
        match key {
            "newmtl" => {
                let name = rest.join(" ");
                out.entry(name.clone()).or_default();
                cur = Some(name);
            }
            "Kd" | "Ks" | "Ns" | "map_Kd" => {
                let Some(e) = cur.as_ref().and_then(|c| out.get_mut(c)) else {
                    continue;
                };
                match key {
                    "Kd" => {
                        let v = nums(&rest);
                        if v.len() >= 3 {
                            e.kd = Some([v[0], v[1], v[2]]);
                        }
                    }
                    "Ks" => e.ks = nums(&rest).first().copied(),
                    "Ns" => e.ns = nums(&rest).first().copied(),
                    // The file name is the last token (options such as -s may precede it).
                    _ => e.map_kd = rest.last().map(|s| s.to_string()),
                }
            }
            _ => {}
        }
    }
    Ok(out)
}

fn material_of(
    e: &MtlEntry,
    base: &Path,
    cache: &mut HashMap<String, Arc<Texture>>,
) -> Result<Material> {
    let mut m = Material::plain(e.kd.unwrap_or([0.8; 3]));
    if let Some(ks) = e.ks {
        m.specular = ks.clamp(0.0, 1.0) * 0.5;
    }
    if let Some(ns) = e.ns {
        m.shininess = ns.clamp(1.0, 200.0);
    }
    if let Some(file) = &e.map_kd {
        let tex = match cache.get(file) {
            Some(t) => t.clone(),
            None => {
                let p = base.join(file);
                let img = image::open(&p)
                    .map_err(|err| {
                        Error::invalid("mesh texture", format!("{}: {err}", p.display()))
                    })?
                    .into_rgb8();
                let t = Arc::new(Texture::from_image(&img));
                cache.insert(file.clone(), t.clone());
                t
            }
        };
        m.texture = Some(tex);
        if e.kd.is_none() {
            m.albedo = [1.0; 3];
        }
    }
    Ok(m)
}

/// A part under construction: material name, mesh, (v, vt, vn) → vertex index, normals missing.
type ObjPart = (String, Mesh, HashMap<(usize, usize, usize), u32>, bool);

/// Parses an OBJ file (v, vt, vn, f with any of v, v/vt, v//vn, v/vt/vn, negative indices,
/// polygons; mtllib/usemtl) into one part per material.
fn load_obj(path: &Path) -> Result<Vec<Mesh>> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| Error::NotFound(format!("{}: {e}", path.display())))?;
    let base = path.parent().unwrap_or(Path::new("."));
    let (mut v, mut vt, mut vn) = (
        Vec::<Point3>::new(),
        Vec::<[f32; 2]>::new(),
        Vec::<Vec3>::new(),
    );
    let mut mtls: HashMap<String, MtlEntry> = HashMap::new();
    let mut tex_cache = HashMap::new();
    // Per material name: mesh under construction and its (v, vt, vn) → index map.
    let mut parts: Vec<ObjPart> = Vec::new();
    let mut current = String::new();
    let err = |ln: usize, what: &str| {
        Error::invalid(format!("{}:{ln}", path.display()), what.to_string())
    };
    for (ln, line) in text.lines().enumerate().map(|(i, l)| (i + 1, l)) {
        let mut w = line.split_whitespace();
        let Some(key) = w.next() else { continue };
        let rest: Vec<&str> = w.collect();
        let f = |s: &str| s.parse::<f32>().map_err(|_| err(ln, "not a number"));
        match key {
            "v" if rest.len() >= 3 => v.push(Point3::new(f(rest[0])?, f(rest[1])?, f(rest[2])?)),
            "vt" if rest.len() >= 2 => vt.push([f(rest[0])?, f(rest[1])?]),
            "vn" if rest.len() >= 3 => vn.push(Vec3::new(f(rest[0])?, f(rest[1])?, f(rest[2])?)),
            "mtllib" => {
                for name in &rest {
                    let p = base.join(name);
                    if p.is_file() {
                        mtls.extend(parse_mtl(&p)?);
                    }
                }
            }
            "usemtl" => current = rest.join(" "),
            "f" if rest.len() >= 3 => {
                let k = match parts.iter().position(|p| p.0 == current) {
                    Some(k) => k,
                    None => {
                        let mat = match mtls.get(&current) {
                            Some(e) => material_of(e, base, &mut tex_cache)?,
                            None => Material::plain([0.7; 3]),
                        };
                        let mut m = Mesh::new(mat);
                        m.double_sided = true;
                        parts.push((current.clone(), m, HashMap::new(), false));
                        parts.len() - 1
                    }
                };
                let resolve = |s: &str, n: usize| -> Result<usize> {
                    let i: i64 = s.parse().map_err(|_| err(ln, "bad face index"))?;
                    let r = if i < 0 { n as i64 + i } else { i - 1 };
                    if r < 0 || r >= n as i64 {
                        return Err(err(ln, "face index out of range"));
                    }
                    Ok(r as usize)
                };
                let mut poly = Vec::with_capacity(rest.len());
                for corner in &rest {
                    let mut it = corner.split('/');
                    let vi = resolve(it.next().unwrap_or(""), v.len())?;
                    let ti = match it.next() {
                        Some(s) if !s.is_empty() => resolve(s, vt.len())? + 1,
                        _ => 0,
                    };
                    let ni = match it.next() {
                        Some(s) if !s.is_empty() => resolve(s, vn.len())? + 1,
                        _ => 0,
                    };
                    let (_, mesh, map, missing_n) = &mut parts[k];
                    let idx = *map.entry((vi, ti, ni)).or_insert_with(|| {
                        let n = if ni > 0 { vn[ni - 1] } else { Vec3::zeros() };
                        *missing_n |= ni == 0;
                        let uv = if ti > 0 { vt[ti - 1] } else { [0.0, 0.0] };
                        mesh.vertex(v[vi], n, uv)
                    });
                    poly.push(idx);
                }
                let mesh = &mut parts[k].1;
                for j in 2..poly.len() {
                    mesh.faces.push([poly[0], poly[j - 1], poly[j]]);
                }
            }
            _ => {}
        }
    }
    Ok(parts
        .into_iter()
        .map(|(_, mut m, _, missing_n)| {
            if missing_n {
                m.smooth_normals();
            }
            m
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn obj_with_mtl_and_texture_loads_scaled_and_centred() {
        let dir = std::env::temp_dir().join(format!("sa6d-obj-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut img = image::RgbImage::new(4, 4);
        for (x, _, p) in img.enumerate_pixels_mut() {
            *p = if x < 2 {
                image::Rgb([255, 0, 0])
            } else {
                image::Rgb([0, 0, 255])
            };
        }
        img.save(dir.join("t.png")).unwrap();
        std::fs::write(dir.join("m.mtl"), "newmtl red\nKd 1 1 1\nmap_Kd t.png\n").unwrap();
        std::fs::write(
            dir.join("q.obj"),
            "mtllib m.mtl\nv 0 0 0\nv 0.1 0 0\nv 0.1 0.1 0\nv 0 0.1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n\
             usemtl red\nf 1/1 2/2 3/3 4/4\n",
        )
        .unwrap();
        let m = load_mesh_object(&dir.join("q.obj"), 1000.0, "q".into()).unwrap();
        assert_eq!(m.parts.len(), 1);
        assert_eq!(m.parts[0].faces.len(), 2);
        let (lo, hi) = m.bounds();
        assert!((hi.x - lo.x - 100.0).abs() < 1e-3 && (lo.x + 50.0).abs() < 1e-3);
        let t = m.parts[0].material.texture.as_ref().unwrap();
        assert!(t.sample(0.2, 0.5)[0] > 0.95 && t.sample(0.8, 0.5)[2] > 0.95);
        assert!(load_mesh_object(&dir.join("q.obj"), 0.0, "q".into()).is_err());
        std::fs::write(dir.join("bad.obj"), "v 0 0 0\nf 1 2 3\n").unwrap();
        let e = load_mesh_object(&dir.join("bad.obj"), 1.0, "b".into()).unwrap_err();
        assert!(e.to_string().contains("out of range"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }

    /// The symmetry written for a loaded mesh: a plain cylinder is continuous about its axis,
    /// a plain box has a half turn, the same box printed with a label has neither.
    #[test]
    fn mesh_symmetry_follows_shape_and_print() {
        use crate::synth::shapes::{cuboid, cylinder};
        use rand::SeedableRng;
        let object = |mesh: Mesh| ObjectModel {
            name: "m".into(),
            kind: ObjectKind::External,
            parts: vec![mesh],
            rests: vec![UnitQuaternion::identity()],
            symmetry: Symmetry::None,
        };
        let grey = Material::plain([0.6, 0.6, 0.6]);
        match detected_symmetry(&object(cylinder(40.0, 120.0, 48, grey.clone()))) {
            Symmetry::Continuous { axis, offset_mm } => {
                assert!(axis.z.abs() > 0.99, "{axis:?}");
                assert!(offset_mm.xy().norm() < 2.0, "{offset_mm:?}");
            }
            other => panic!("plain cylinder: {other:?}"),
        }
        let size = Vec3::new(90.0, 50.0, 150.0);
        assert!(matches!(
            detected_symmetry(&object(cuboid(size, grey))),
            Symmetry::Discrete(_)
        ));
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let label = Material::textured(Arc::new(crate::synth::textures::label(&mut rng, 256)), 0.2);
        assert!(matches!(
            detected_symmetry(&object(cuboid(size, label))),
            Symmetry::None
        ));
    }
}
