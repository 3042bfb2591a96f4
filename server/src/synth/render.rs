//! Rendering one view of a layout: visibility pass over table and objects, deferred shading
//! (Lambertian + ambient + directional + mild Phong specular, textures and vertex colours),
//! per-instance visible and full-silhouette masks, and noise-free depth in mm.

use image::{GrayImage, Luma, Rgb, RgbImage};

use crate::math::{Intrinsics, Iso3, Point3, Vec3};
use crate::synth::mesh::{Material, Mesh, ObjectModel};
use crate::synth::raster::{GBuffer, Rasterizer, FAR};
use crate::synth::scene::Layout;
use crate::synth::shapes::grid;

/// Half the side of the table top, mm.
pub const TABLE_HALF_MM: f32 = 1200.0;

/// A table top: a textured square at z = 0 centred on the world origin.
pub fn table_mesh(material: Material) -> Mesh {
    let h = TABLE_HALF_MM;
    grid(8, 8, [6.0, 6.0], material, |s, t| {
        (
            Vec3::new(-h + 2.0 * h * s, -h + 2.0 * h * t, 0.0),
            Vec3::z(),
        )
    })
}

/// One instance's masks and pixel counts.
#[derive(Debug, Clone)]
pub struct InstanceRender {
    /// Visible pixels (255 inside).
    pub mask_visib: GrayImage,
    /// Full silhouette, also where hidden (255 inside).
    pub mask_full: GrayImage,
    /// Pixels of the full silhouette inside the image.
    pub px_count_all: u64,
    /// Visible pixels.
    pub px_count_visib: u64,
}

/// A rendered view before sensor noise.
#[derive(Debug, Clone)]
pub struct CleanView {
    /// Shaded colour.
    pub rgb: RgbImage,
    /// Noise-free camera-frame depth in mm, 0 where nothing (background).
    pub depth_mm: Vec<f32>,
    /// Per placement of the layout, in order.
    pub instances: Vec<InstanceRender>,
}

struct Drawable<'a> {
    mesh: &'a Mesh,
    camera_from_mesh: Iso3,
}

fn draw(r: &mut Rasterizer, d: &Drawable, id: u16) {
    let pts: Vec<Vec3> = d
        .mesh
        .positions
        .iter()
        .map(|p| (d.camera_from_mesh * p).coords)
        .collect();
    for (t, f) in d.mesh.faces.iter().enumerate() {
        let tri = f.map(|i| pts[i as usize]);
        r.triangle(tri, id, t as u32, !d.mesh.double_sided);
    }
}

/// Projected pixel box (x0, y0, x1, y1 exclusive) of a drawable set; whole image if any point
/// is near or behind the camera.
fn pixel_box(k: &Intrinsics, w: u32, h: u32, ds: &[Drawable]) -> (u32, u32, u32, u32) {
    let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
    for d in ds {
        for p in &d.mesh.positions {
            let c = d.camera_from_mesh * p;
            if c.z < 20.0 {
                return (0, 0, w, h);
            }
            let (u, v) = k.project(&c).unwrap_or((0.0, 0.0));
            x0 = x0.min(u);
            y0 = y0.min(v);
            x1 = x1.max(u);
            y1 = y1.max(v);
        }
    }
    let cl = |v: f64, n: u32| (v.max(0.0) as u32).min(n);
    (
        cl(x0 - 2.0, w),
        cl(y0 - 2.0, h),
        cl(x1 + 3.0, w),
        cl(y1 + 3.0, h),
    )
}

/// Renders a layout from `camera_from_world` (mm): colour, clean depth and instance masks.
pub fn render_clean(
    models: &[ObjectModel],
    table: &Mesh,
    layout: &Layout,
    camera_from_world: &Iso3,
    k: &Intrinsics,
    width: u32,
    height: u32,
) -> CleanView {
    // Drawable 0 is the table; then the parts of each placement.
    let mut drawables = vec![Drawable {
        mesh: table,
        camera_from_mesh: *camera_from_world,
    }];
    let mut owner = vec![usize::MAX];
    for (pi, p) in layout.placements.iter().enumerate() {
        for part in &models[p.model].parts {
            drawables.push(Drawable {
                mesh: part,
                camera_from_mesh: camera_from_world * p.world_from_object,
            });
            owner.push(pi);
        }
    }
    let mut gb = GBuffer::new(width, height);
    {
        let mut r = Rasterizer::new(*k, &mut gb);
        for (i, d) in drawables.iter().enumerate() {
            draw(&mut r, d, (i + 1) as u16);
        }
    }
    let rgb = shade(&gb, &drawables, layout, camera_from_world, k);
    let depth_mm: Vec<f32> = gb
        .depth_mm
        .iter()
        .map(|&z| if z == FAR { 0.0 } else { z })
        .collect();

    // Full silhouettes: each instance alone, depth-only, in its own pixel box.
    let mut scratch = GBuffer::new(width, height);
    let n = width as usize * height as usize;
    let mut instances = Vec::with_capacity(layout.placements.len());
    for pi in 0..layout.placements.len() {
        let mine: Vec<Drawable> = drawables
            .iter()
            .zip(&owner)
            .filter(|(_, &o)| o == pi)
            .map(|(d, _)| Drawable {
                mesh: d.mesh,
                camera_from_mesh: d.camera_from_mesh,
            })
            .collect();
        {
            let mut r = Rasterizer::new(*k, &mut scratch);
            for d in &mine {
                draw(&mut r, d, 1);
            }
        }
        let (x0, y0, x1, y1) = pixel_box(k, width, height, &mine);
        let mut full = GrayImage::new(width, height);
        let mut visib = GrayImage::new(width, height);
        let (mut all, mut vis) = (0u64, 0u64);
        for y in y0..y1 {
            for x in x0..x1 {
                let i = (y * width + x) as usize;
                if scratch.id[i] != 0 {
                    full.put_pixel(x, y, Luma([255]));
                    all += 1;
                    scratch.id[i] = 0;
                    scratch.depth_mm[i] = FAR;
                }
            }
        }
        for i in 0..n {
            let id = gb.id[i] as usize;
            if id > 0 && owner[id - 1] == pi {
                visib.put_pixel(i as u32 % width, i as u32 / width, Luma([255]));
                vis += 1;
            }
        }
        instances.push(InstanceRender {
            mask_visib: visib,
            mask_full: full,
            px_count_all: all,
            px_count_visib: vis,
        });
    }
    CleanView {
        rgb,
        depth_mm,
        instances,
    }
}

fn shade(
    gb: &GBuffer,
    ds: &[Drawable],
    layout: &Layout,
    camera_from_world: &Iso3,
    k: &Intrinsics,
) -> RgbImage {
    let (w, h) = (gb.width, gb.height);
    let light = layout.light;
    let l_cam = (camera_from_world.rotation * light.towards_light).normalize();
    let mut img = RgbImage::new(w, h);
    for y in 0..h {
        for x in 0..w {
            let i = (y * w + x) as usize;
            let id = gb.id[i] as usize;
            if id == 0 {
                // Background beyond the table: a dim vertical gradient.
                let g = 0.25 + 0.15 * (y as f32 / h as f32);
                img.put_pixel(
                    x,
                    y,
                    Rgb([(g * 200.0) as u8, (g * 210.0) as u8, (g * 230.0) as u8]),
                );
                continue;
            }
            let d = &ds[id - 1];
            let m = d.mesh;
            let f = m.faces[gb.tri[i] as usize];
            let [b1, b2] = gb.bary[i];
            let b0 = 1.0 - b1 - b2;
            let [i0, i1, i2] = f.map(|v| v as usize);
            let n_obj = m.normals[i0] * b0 + m.normals[i1] * b1 + m.normals[i2] * b2;
            let mut n = (d.camera_from_mesh.rotation * n_obj)
                .try_normalize(1e-12)
                .unwrap_or(Vec3::z());
            let p = k.back_project(x as f64 + 0.5, y as f64 + 0.5, gb.depth_mm[i] as f64);
            let view = -p.coords.normalize();
            if n.dot(&view) < 0.0 {
                n = -n; // inside of open surfaces, or mesh normals at grazing angles
            }
            let mut albedo = m.material.albedo;
            if let Some(t) = &m.material.texture {
                let u = m.uvs[i0][0] * b0 + m.uvs[i1][0] * b1 + m.uvs[i2][0] * b2;
                let v = m.uvs[i0][1] * b0 + m.uvs[i1][1] * b1 + m.uvs[i2][1] * b2;
                let s = t.sample(u, v);
                albedo = std::array::from_fn(|c| albedo[c] * s[c]);
            }
            if !m.colors.is_empty() {
                let (c0, c1, c2) = (m.colors[i0], m.colors[i1], m.colors[i2]);
                albedo =
                    std::array::from_fn(|c| albedo[c] * (c0[c] * b0 + c1[c] * b1 + c2[c] * b2));
            }
            let diffuse = n.dot(&l_cam).max(0.0) * light.diffuse;
            let half = (l_cam + view).try_normalize(1e-9).unwrap_or(n);
            let spec = if diffuse > 0.0 {
                m.material.specular * n.dot(&half).max(0.0).powf(m.material.shininess)
            } else {
                0.0
            };
            let px: [u8; 3] = std::array::from_fn(|c| {
                let v = (albedo[c] * (light.ambient + diffuse) + spec) * light.tint[c];
                (v.clamp(0.0, 1.0) * 255.0).round() as u8
            });
            img.put_pixel(x, y, Rgb(px));
        }
    }
    img
}

/// Depth (mm) where a camera ray through pixel centre (u, v) first meets the posed mesh,
/// by brute-force ray casting; an independent check of the rasterizer.
pub fn ray_cast_depth(
    mesh: &Mesh,
    camera_from_mesh: &Iso3,
    k: &Intrinsics,
    u: f64,
    v: f64,
) -> Option<f32> {
    let dir = k.back_project(u, v, 1.0).coords;
    let mut best: Option<f32> = None;
    let pts: Vec<Point3> = mesh
        .positions
        .iter()
        .map(|p| camera_from_mesh * p)
        .collect();
    for f in &mesh.faces {
        let [a, b, c] = f.map(|i| pts[i as usize].coords);
        let (e1, e2) = (b - a, c - a);
        let pv = dir.cross(&e2);
        let det = e1.dot(&pv);
        if det.abs() < 1e-9 {
            continue;
        }
        let inv = 1.0 / det;
        let tv = -a;
        let s = tv.dot(&pv) * inv;
        if !(0.0..=1.0).contains(&s) {
            continue;
        }
        let qv = tv.cross(&e1);
        let t2 = dir.dot(&qv) * inv;
        if t2 < 0.0 || s + t2 > 1.0 {
            continue;
        }
        let z = e2.dot(&qv) * inv; // dir has z = 1, so the ray parameter is the depth
        if z > 0.0 && best.is_none_or(|b| z < b) {
            best = Some(z);
        }
    }
    best
}
