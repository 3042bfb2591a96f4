//! Mesh helpers shared by the model-quality dev tools (`model_quality`, `model_stats`).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sa6d::math::Point3;

/// Surface samples per square millimetre of mesh.
const SAMPLES_PER_MM2: f64 = 0.5;

/// Area-weighted random points on the mesh surface, metres (seeded).
pub fn sample_surface(vertices_mm: &[Point3], faces: &[[u32; 3]], seed: u64) -> Vec<Point3> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::new();
    for f in faces {
        let [a, b, c] = f.map(|i| vertices_mm[i as usize]);
        let area = 0.5 * (b - a).cross(&(c - a)).norm() as f64;
        let expected = area * SAMPLES_PER_MM2;
        let mut n = expected.floor() as usize;
        if rng.gen::<f64>() < expected - n as f64 {
            n += 1;
        }
        for _ in 0..n {
            let (mut u, mut v) = (rng.gen::<f32>(), rng.gen::<f32>());
            if u + v > 1.0 {
                (u, v) = (1.0 - u, 1.0 - v);
            }
            let p = a + (b - a) * u + (c - a) * v;
            out.push(Point3::from(p.coords * 1e-3));
        }
    }
    out
}
