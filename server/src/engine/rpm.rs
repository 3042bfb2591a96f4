//! Region proposal (RPM): the target segment's local cloud is registered globally against the
//! canonical cloud (FPFH → RANSAC and FGR → ICP), which gives `T_init` and, from it and d̂, the ROI.
//!
//! Everything here is in metres; the contract's millimetres never reach this file.

use crate::engine::model::CanonicalCloud;
use crate::error::{Error, Result};
use crate::frame::RgbdFrame;
use crate::geometry::cloud::{from_rgbd, PointCloud};
use crate::geometry::fpfh::{Fpfh, FPFH_DIM};
use crate::geometry::kdtree::KdTree;
use crate::geometry::pipeline::{
    downsample_with_normals, register_prepared, with_features, NormalHint, PipelineParams,
    PreparedCloud,
};
use crate::math::{Iso3, Point3, Real};

/// Voxel side used for registration against a canonical cloud of diameter `diameter_m`: about
/// 40 voxels across the object, within 3–10 mm.
pub fn registration_voxel_m(diameter_m: Real) -> Real {
    (diameter_m / 40.0).clamp(0.003, 0.010)
}

/// Registration parameters for an object of diameter `diameter_m`, with a RANSAC budget that
/// fits the query latency. RANSAC stops at 10 000 draws and the final ICP at 15 iterations:
/// refinement runs ICP again from T_init and from every raw RANSAC / FGR candidate, so a longer
/// budget here buys no accuracy. The confidence exit is checked every 1 024 draws (two
/// batches), so a search that has found its model stops well before the cap.
pub fn registration_params(diameter_m: Real, seed: u64) -> PipelineParams {
    let mut p = PipelineParams::for_voxel(registration_voxel_m(diameter_m));
    p.ransac.max_iterations = 10_000;
    p.ransac.round_batches = 2;
    p.icp.max_iterations = 15;
    p.ransac.seed = seed;
    p.fgr.seed = seed;
    p
}

/// The canonical cloud made ready for registration: points with normals, kd-tree, FPFH.
pub fn canonical_index(c: &CanonicalCloud) -> Result<PreparedCloud> {
    let tree = KdTree::new(&c.points_in_object)?;
    let features: Vec<Fpfh> = c
        .fpfh
        .chunks_exact(FPFH_DIM)
        .map(|ch| {
            let mut f = [0f32; FPFH_DIM];
            f.copy_from_slice(ch);
            f
        })
        .collect();
    if features.len() != c.points_in_object.len() {
        return Err(Error::invalid(
            "model.canonical.fpfh",
            "must hold one descriptor per point",
        ));
    }
    Ok(PreparedCloud {
        cloud: PointCloud {
            points: c.points_in_object.clone(),
            normals: Some(c.normals_in_object.clone()),
            colors: Some(c.colors.clone()),
        },
        tree,
        features,
    })
}

/// Back-projects the masked pixels (metres, camera frame) and drops flying pixels: points more
/// than one diameter from the median point (mixed depth at segment borders, leaks into the
/// background). Also returns the share of the pixels with depth that were kept: a segment
/// mostly beyond one diameter of its median (a wall, the table) cannot be the object.
pub fn local_cloud(
    frame: &RgbdFrame,
    mask: &[bool],
    diameter_m: Real,
) -> Result<(PointCloud, f32)> {
    let raw = from_rgbd(frame, Some(mask))?;
    if raw.len() < 10 {
        return Err(Error::invalid(
            "target segment",
            format!("only {} pixels with depth", raw.len()),
        ));
    }
    let median = |mut v: Vec<f32>| {
        let mid = v.len() / 2;
        *v.select_nth_unstable_by(mid, |a, b| a.total_cmp(b)).1
    };
    let centre = Point3::new(
        median(raw.points.iter().map(|p| p.x).collect()),
        median(raw.points.iter().map(|p| p.y).collect()),
        median(raw.points.iter().map(|p| p.z).collect()),
    );
    let keep: Vec<bool> = raw
        .points
        .iter()
        .map(|p| (p - centre).norm() <= diameter_m)
        .collect();
    let colors = raw.colors.as_ref().map(|c| {
        c.iter()
            .zip(&keep)
            .filter(|(_, &k)| k)
            .map(|(c, _)| *c)
            .collect()
    });
    let points: Vec<Point3> = raw
        .points
        .iter()
        .zip(&keep)
        .filter(|(_, &k)| k)
        .map(|(p, _)| *p)
        .collect();
    let kept_share = points.len() as f32 / raw.len() as f32;
    Ok((
        PointCloud {
            points,
            normals: None,
            colors,
        },
        kept_share,
    ))
}

/// Downsamples the local cloud with camera-facing normals (for ICP and scoring) and, when
/// `with_fpfh`, adds descriptors for global registration.
pub fn prepare_local(
    cloud_in_camera: &PointCloud,
    params: &PipelineParams,
    with_fpfh: bool,
) -> Result<PreparedCloud> {
    let (down, tree) = downsample_with_normals(
        cloud_in_camera,
        NormalHint::Viewpoint(Point3::origin()),
        params,
        "target segment",
    )?;
    if with_fpfh {
        with_features(down, tree, params)
    } else {
        Ok(PreparedCloud {
            cloud: down,
            tree,
            features: Vec::new(),
        })
    }
}

/// What the region proposal found.
#[derive(Debug, Clone)]
pub struct Proposal {
    /// T_init: the refined global registration, `camera_from_object` in metres.
    pub camera_from_object: Iso3,
    /// The raw RANSAC and FGR estimates (before ICP), as further hypotheses.
    pub global_estimates: Vec<Iso3>,
    /// Share of local points the final transform explains.
    pub fitness: f64,
}

/// Global registration of the local cloud (source, camera frame) onto the canonical cloud
/// (target, object frame); returns camera_from_object.
pub fn propose(
    local: &PreparedCloud,
    canonical: &PreparedCloud,
    params: &PipelineParams,
) -> Result<Proposal> {
    let reg = register_prepared(local, canonical, params)?;
    let global_estimates = [&reg.ransac, &reg.fgr]
        .into_iter()
        .flatten()
        .map(|g| g.target_from_source.inverse())
        .collect();
    tracing::trace!(
        fitness = reg.fitness,
        method = reg.global_method,
        ms = reg.times.total_ms,
        "region proposal"
    );
    Ok(Proposal {
        camera_from_object: reg.target_from_source.inverse(),
        global_estimates,
        fitness: reg.fitness,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::refine::{refine_all, Hypothesis, ScoringContext, Source};
    use crate::engine::testutil::{canonical, pose, scene};
    use crate::geometry::kabsch::pose_error;
    use crate::math::Vec3;

    #[test]
    fn region_proposal_and_refinement_recover_the_pose() {
        let diameter = 0.15;
        let params = registration_params(diameter, 0);
        let canon = canonical(params.voxel_m);
        let index = canonical_index(&canon).unwrap();
        let mut good = 0;
        for (i, truth) in [
            pose(0.4, 0.3, 0.2),
            pose(2.0, -0.5, 1.0),
            pose(-1.0, 2.5, 0.3),
        ]
        .iter()
        .enumerate()
        {
            let (frame, mask) = scene(truth);
            let (local, _) = local_cloud(&frame, &mask, diameter).unwrap();
            let prepared = prepare_local(&local, &params, true).unwrap();
            let prop = propose(&prepared, &index, &params).unwrap();
            let (rot_deg, t_m) = pose_error(&prop.camera_from_object, truth);
            // Refinement from a perturbed truth must come back and score high.
            let perturbed =
                truth * Iso3::new(Vec3::new(0.01, 0.005, -0.01), Vec3::new(0.1, -0.08, 0.05));
            let ctx = ScoringContext::new(&frame, &mask, &index, diameter, params.voxel_m, 4);
            let hyps = [Hypothesis {
                camera_from_object: perturbed,
                source: Source::Naive,
            }];
            let refined = refine_all(&hyps, &prepared, &ctx, true, params.voxel_m).unwrap();
            let (r2, t2) = pose_error(&refined[0].camera_from_object, truth);
            assert!(r2 < 3.0 && t2 < 0.005, "case {i}: refine {r2}° {t2} m");
            let geometry = refined[0].score.depth_agreement * refined[0].score.silhouette_iou;
            assert!(geometry > 0.7, "{:?}", refined[0].score);
            eprintln!("case {i}: rpm {rot_deg:.1}° {t_m:.4} m (fitness {:.2}, {} local, {} canonical), refined {r2:.2}° {t2:.4} m", prop.fitness, prepared.cloud.len(), index.cloud.len());
            if rot_deg < 5.0 && t_m < 0.01 {
                good += 1;
            }
        }
        assert!(good >= 2, "region proposal found {good} of 3");
    }
}
