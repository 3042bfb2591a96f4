//! Renderable meshes: geometry with normals and UVs, a material (colour, texture, specular),
//! and objects made of such parts, with their stable resting orientations and symmetries.

use std::sync::Arc;

use nalgebra::UnitQuaternion;

use crate::dataset::ModelMesh;
use crate::math::{Point3, Real, Vec3};

/// An RGB texture sampled bilinearly with wrap-around (values in 0..1, linear).
#[derive(Debug, Clone)]
pub struct Texture {
    /// Width in texels.
    pub width: u32,
    /// Height in texels.
    pub height: u32,
    /// Row-major RGB, 0..1.
    pub texels: Vec<[f32; 3]>,
}

impl Texture {
    /// Converts an 8-bit image.
    pub fn from_image(img: &image::RgbImage) -> Self {
        Self {
            width: img.width().max(1),
            height: img.height().max(1),
            texels: img
                .pixels()
                .map(|p| p.0.map(|c| c as f32 / 255.0))
                .collect(),
        }
    }

    /// Colour at texture coordinates (u right, v up as in OBJ), bilinear, wrapping.
    pub fn sample(&self, u: f32, v: f32) -> [f32; 3] {
        if self.texels.is_empty() {
            return [1.0; 3];
        }
        let (w, h) = (self.width as f32, self.height as f32);
        let x = (u - u.floor()) * w - 0.5;
        let y = (1.0 - (v - v.floor())) * h - 0.5;
        let (x0, y0) = (x.floor(), y.floor());
        let (fx, fy) = (x - x0, y - y0);
        let wrap = |a: f32, n: u32| (a as i64).rem_euclid(n as i64) as usize;
        let (xa, xb) = (wrap(x0, self.width), wrap(x0 + 1.0, self.width));
        let (ya, yb) = (wrap(y0, self.height), wrap(y0 + 1.0, self.height));
        let t = |x: usize, y: usize| self.texels[y * self.width as usize + x];
        let (a, b, c, d) = (t(xa, ya), t(xb, ya), t(xa, yb), t(xb, yb));
        std::array::from_fn(|i| {
            (a[i] * (1.0 - fx) + b[i] * fx) * (1.0 - fy) + (c[i] * (1.0 - fx) + d[i] * fx) * fy
        })
    }
}

/// How a surface reflects light.
#[derive(Debug, Clone)]
pub struct Material {
    /// Base colour (linear 0..1), multiplied with the texture and vertex colours.
    pub albedo: [f32; 3],
    /// Optional texture (needs UVs on the mesh).
    pub texture: Option<Arc<Texture>>,
    /// Specular strength (0 = matte).
    pub specular: f32,
    /// Phong exponent of the highlight.
    pub shininess: f32,
}

impl Material {
    /// A plain matte colour.
    pub fn plain(albedo: [f32; 3]) -> Self {
        Self {
            albedo,
            texture: None,
            specular: 0.1,
            shininess: 20.0,
        }
    }

    /// A textured material with a white base.
    pub fn textured(texture: Arc<Texture>, specular: f32) -> Self {
        Self {
            albedo: [1.0; 3],
            texture: Some(texture),
            specular,
            shininess: 30.0,
        }
    }
}

/// A triangle mesh in its object frame (mm), counter-clockwise faces seen from outside.
#[derive(Debug, Clone)]
pub struct Mesh {
    /// Vertex positions, mm.
    pub positions: Vec<Point3>,
    /// Unit vertex normals (same length as `positions`).
    pub normals: Vec<Vec3>,
    /// Texture coordinates (same length as `positions`; zeros when untextured).
    pub uvs: Vec<[f32; 2]>,
    /// Optional per-vertex colours (linear 0..1), empty when absent.
    pub colors: Vec<[f32; 3]>,
    /// Triangles.
    pub faces: Vec<[u32; 3]>,
    /// Surface reflectance.
    pub material: Material,
    /// Render both sides (open surfaces, meshes of unknown winding) instead of culling back faces.
    pub double_sided: bool,
}

impl Mesh {
    /// An empty mesh with a material.
    pub fn new(material: Material) -> Self {
        Self {
            positions: Vec::new(),
            normals: Vec::new(),
            uvs: Vec::new(),
            colors: Vec::new(),
            faces: Vec::new(),
            material,
            double_sided: false,
        }
    }

    /// Adds a vertex and returns its index.
    pub fn vertex(&mut self, p: Point3, n: Vec3, uv: [f32; 2]) -> u32 {
        self.positions.push(p);
        self.normals
            .push(n.try_normalize(1e-12).unwrap_or(Vec3::z()));
        self.uvs.push(uv);
        (self.positions.len() - 1) as u32
    }

    /// Applies a rigid transform plus a per-axis scale (`p ↦ rotation · (scale ⊙ p) + translation`)
    /// to positions and normals.
    pub fn transform(&mut self, scale: Vec3, rotation: &UnitQuaternion<Real>, translation: Vec3) {
        for p in &mut self.positions {
            *p = Point3::from(rotation * p.coords.component_mul(&scale) + translation);
        }
        let inv = Vec3::new(1.0 / scale.x, 1.0 / scale.y, 1.0 / scale.z);
        for n in &mut self.normals {
            *n = (rotation * n.component_mul(&inv))
                .try_normalize(1e-12)
                .unwrap_or(Vec3::z());
        }
    }

    /// Recomputes smooth vertex normals from the faces (area-weighted).
    pub fn smooth_normals(&mut self) {
        let mut acc = vec![Vec3::zeros(); self.positions.len()];
        for f in &self.faces {
            let [a, b, c] = f.map(|i| self.positions[i as usize]);
            let n = (b - a).cross(&(c - a));
            for &i in f {
                acc[i as usize] += n;
            }
        }
        self.normals = acc
            .into_iter()
            .map(|n| n.try_normalize(1e-12).unwrap_or(Vec3::z()))
            .collect();
    }

    /// Signed volume (mm³): positive for a closed mesh with outward counter-clockwise faces.
    pub fn signed_volume(&self) -> f64 {
        self.faces
            .iter()
            .map(|f| {
                let [a, b, c] = f.map(|i| self.positions[i as usize].coords.cast::<f64>());
                a.dot(&b.cross(&c)) / 6.0
            })
            .sum()
    }

    /// Albedo of vertex `i` (material × texture × vertex colour), for exported vertex colours.
    pub fn vertex_albedo(&self, i: usize) -> [f32; 3] {
        let mut c = self.material.albedo;
        if let Some(t) = &self.material.texture {
            let s = t.sample(self.uvs[i][0], self.uvs[i][1]);
            c = std::array::from_fn(|k| c[k] * s[k]);
        }
        if let Some(v) = self.colors.get(i) {
            c = std::array::from_fn(|k| c[k] * v[k]);
        }
        c
    }
}

/// Which appearance/geometry family an object belongs to (what the benchmark reports on).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ObjectKind {
    /// Distinctive shape (drill-, animal-, puncher-like compounds): geometry alone fixes the pose.
    Shape,
    /// Textured box, can or bottle: only the appearance fixes the rotation.
    Appearance,
    /// A mesh loaded from a file.
    External,
    /// Clutter only, never a target.
    Distractor,
}

/// Symmetry of an object, written into `models_info.json`.
#[derive(Debug, Clone, PartialEq)]
pub enum Symmetry {
    /// No symmetry: ADD.
    None,
    /// Any rotation about the object's z axis (through the origin).
    ContinuousZ,
    /// Any rotation about `axis` (unit, object frame) through `offset_mm`.
    Continuous {
        /// Unit direction.
        axis: Vec3,
        /// A point on the axis, mm.
        offset_mm: Vec3,
    },
    /// The listed rotations (besides identity) map the object onto itself.
    Discrete(Vec<UnitQuaternion<Real>>),
}

/// A renderable object: parts in one object frame (origin at the bounding-box centre, mm).
#[derive(Debug, Clone)]
pub struct ObjectModel {
    /// A readable name (e.g. "drill_3").
    pub name: String,
    /// The family, for reporting.
    pub kind: ObjectKind,
    /// Parts, each with its own material.
    pub parts: Vec<Mesh>,
    /// Stable resting orientations (rest_from_object), the first one upright.
    pub rests: Vec<UnitQuaternion<Real>>,
    /// Symmetry for ADD-S.
    pub symmetry: Symmetry,
}

impl ObjectModel {
    /// Axis-aligned bounds of all parts.
    pub fn bounds(&self) -> (Point3, Point3) {
        let mut lo = Point3::new(Real::MAX, Real::MAX, Real::MAX);
        let mut hi = Point3::new(Real::MIN, Real::MIN, Real::MIN);
        for p in self.parts.iter().flat_map(|m| &m.positions) {
            lo = lo.inf(p);
            hi = hi.sup(p);
        }
        (lo, hi)
    }

    /// Moves the object frame's origin to the bounding-box centre (BOP models are centred).
    pub fn recentre(&mut self) {
        let (lo, hi) = self.bounds();
        let c = (lo.coords + hi.coords) * 0.5;
        for m in &mut self.parts {
            for p in &mut m.positions {
                *p -= c;
            }
        }
    }

    /// All parts merged into one PLY mesh (mm) with per-vertex colours, for `models/`.
    pub fn to_model_mesh(&self) -> ModelMesh {
        let mut out = ModelMesh {
            colors: Some(Vec::new()),
            normals: Some(Vec::new()),
            ..Default::default()
        };
        for m in &self.parts {
            let base = out.vertices_mm.len() as u32;
            out.vertices_mm.extend_from_slice(&m.positions);
            out.normals.as_mut().unwrap().extend_from_slice(&m.normals);
            let colors = out.colors.as_mut().unwrap();
            for i in 0..m.positions.len() {
                colors.push(
                    m.vertex_albedo(i)
                        .map(|c| (c.clamp(0.0, 1.0) * 255.0).round() as u8),
                );
            }
            out.faces
                .extend(m.faces.iter().map(|f| f.map(|i| i + base)));
        }
        out
    }

    /// Total triangle count.
    pub fn triangle_count(&self) -> usize {
        self.parts.iter().map(|m| m.faces.len()).sum()
    }
}
