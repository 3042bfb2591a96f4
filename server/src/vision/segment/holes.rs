//! Dark depth holes: a surface that returns no depth (a black marker cap, a dark or shiny print)
//! leaves a hole on the object whose colour matches neither the object's lit parts nor the
//! surface behind it, so the colour-closest fill leaves it out. A depth shadow beside an object,
//! the other common hole, shows the colour of the surface it falls on. So a hole that is left
//! after filling, touches one segment only, is not larger than half of it, and differs in colour
//! from the unsegmented surface around it by at least `dark_hole_min_de`, joins that segment.

use super::border::neighbours;
use super::grow::{HalfRes, Role};
use super::join::delta_e;
use super::SegmentorConfig;

/// Largest hole, as a share of the segment it touches, that may join it: a no-depth region
/// bigger than that is more likely background (a monitor, a far wall) than a part of the object.
const MAX_HOLE_SHARE: f64 = 0.5;

/// Gives each remaining depth hole that meets the rule in the module docs to the one segment it
/// touches. Labels keep their values (no new ids).
pub(super) fn claim_dark_holes(
    half: &HalfRes,
    labels: &mut [u32],
    role: &[Role],
    cfg: &SegmentorConfig,
) {
    if cfg.dark_hole_min_de <= 0.0 {
        return;
    }
    let (w, h) = (half.w, half.h);
    let open = |labels: &[u32], i: usize| labels[i] == 0 && role[i] == Role::Hole;
    let mut size = std::collections::HashMap::<u32, u32>::new();
    for &l in labels.iter() {
        if l != 0 {
            *size.entry(l).or_insert(0) += 1;
        }
    }
    let mut seen = vec![false; w * h];
    let mut stack = Vec::new();
    let mut comp = Vec::new();
    for start in 0..w * h {
        if seen[start] || !open(labels, start) {
            continue;
        }
        seen[start] = true;
        stack.push(start);
        comp.clear();
        // Touched segment (0 = none yet, u32::MAX = several), hole colour sum, surround colour sum.
        let mut touched = 0u32;
        let mut hole_lab = [0f64; 3];
        let mut around_lab = [0f64; 4];
        while let Some(i) = stack.pop() {
            comp.push(i);
            for (s, c) in hole_lab.iter_mut().zip(half.lab[i]) {
                *s += c as f64;
            }
            for j in neighbours(i, w, h) {
                if open(labels, j) {
                    if !seen[j] {
                        seen[j] = true;
                        stack.push(j);
                    }
                } else if labels[j] != 0 {
                    touched = match touched {
                        0 => labels[j],
                        t if t == labels[j] => t,
                        _ => u32::MAX,
                    };
                } else if half.z[j] > 0.0 {
                    let c = half.lab[j];
                    around_lab = [
                        around_lab[0] + c[0] as f64,
                        around_lab[1] + c[1] as f64,
                        around_lab[2] + c[2] as f64,
                        around_lab[3] + 1.0,
                    ];
                }
            }
        }
        if touched == 0 || touched == u32::MAX {
            continue;
        }
        let seg_px = size.get(&touched).copied().unwrap_or(0) as f64;
        if comp.len() as f64 > MAX_HOLE_SHARE * seg_px {
            continue;
        }
        let k = comp.len() as f64;
        let hole = hole_lab.map(|v| (v / k) as f32);
        let differs = around_lab[3] == 0.0 || {
            let a = around_lab[3];
            let around =
                [around_lab[0] / a, around_lab[1] / a, around_lab[2] / a].map(|v| v as f32);
            delta_e(hole, around) >= cfg.dark_hole_min_de
        };
        if differs {
            tracing::trace!(segment = touched, pixels = comp.len(), "dark hole joined");
            for &i in &comp {
                labels[i] = touched;
            }
        }
    }
}
