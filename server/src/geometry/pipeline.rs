//! The whole registration of two clouds: downsample + normals, FPFH, RANSAC and FGR (both from
//! one matching pass), then robust point-to-plane ICP from each global estimate, keeping the
//! better fit. What `sa6d align`, the benchmark and the pose pipeline's region proposal call.

use std::time::Instant;

use super::cloud::{check_registrable, voxel_downsample, PointCloud};
use super::fgr::{fgr, FgrParams};
use super::fpfh::{compute_fpfh, Fpfh, FpfhParams};
use super::grid::OccupancyGrid;
use super::icp::{icp_point_to_plane, IcpParams, IcpResult, RobustKernel};
use super::kabsch::evaluate;
use super::kdtree::KdTree;
use super::matching::match_features;
use super::normals::{estimate_normals, NormalParams, Orientation};
use super::ransac::{ransac, GlobalResult, RansacParams, Scoring};
use crate::error::{Error, Result};
use crate::math::{Iso3, Point3};
use rayon::prelude::*;

/// How to sign the normals of a cloud being prepared.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum NormalHint {
    /// The sensor centre in the cloud's frame (a camera-frame cloud: the origin).
    Viewpoint(Point3),
    /// Agree with the cloud's own (e.g. mesh) normals; falls back to `AwayFromCentroid` without them.
    Existing,
    /// Away from the centroid.
    AwayFromCentroid,
}

/// Every parameter of the pipeline.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PipelineParams {
    /// Voxel side for downsampling, metres; default 5 mm.
    pub voxel_m: f32,
    /// Normal estimation neighbourhood; default 10 mm / 30.
    pub normals: NormalParams,
    /// Descriptor neighbourhood; default 25 mm / 100.
    pub fpfh: FpfhParams,
    /// RANSAC settings (correspondences are the mutual matches, or all forward ones if too few).
    pub ransac: RansacParams,
    /// FGR settings.
    pub fgr: FgrParams,
    /// ICP settings.
    pub icp: IcpParams,
    /// Run RANSAC; default true.
    pub use_ransac: bool,
    /// Run FGR; default true.
    pub use_fgr: bool,
    /// Screening of the global candidates (RANSAC's `keep_top` and FGR's): a short ICP of this
    /// many iterations on at most `screen_points` source points from each, the best fit going on
    /// to the full ICP; default 10 (0 = no screening: full ICP from every candidate).
    pub screen_icp_iterations: usize,
    /// See `screen_icp_iterations`; default 1500.
    pub screen_points: usize,
}

impl Default for PipelineParams {
    fn default() -> Self {
        Self::for_voxel(0.005)
    }
}

impl PipelineParams {
    /// Parameters scaled to a voxel size the way the Open3D tutorials do (normals 2v, FPFH 5v,
    /// global inlier distance 1.5v, ICP 1v).
    pub fn for_voxel(voxel_m: f32) -> Self {
        Self {
            voxel_m,
            normals: NormalParams {
                radius_m: 2.0 * voxel_m,
                max_nn: 30,
            },
            fpfh: FpfhParams {
                radius_m: 5.0 * voxel_m,
                max_nn: 100,
            },
            ransac: RansacParams {
                max_correspondence_m: 1.5 * voxel_m,
                guided_probes: 64,
                keep_top: 8,
                ..Default::default()
            },
            fgr: FgrParams {
                maximum_correspondence_m: 1.5 * voxel_m as f64,
                ..Default::default()
            },
            icp: IcpParams {
                max_correspondence_m: voxel_m,
                kernel: RobustKernel::Tukey(voxel_m as f64),
                ..Default::default()
            },
            use_ransac: true,
            use_fgr: true,
            screen_icp_iterations: 10,
            screen_points: 1500,
        }
    }
}

/// A downsampled cloud with normals, its kd-tree and descriptors: prepare the canonical cloud once,
/// match many queries against it.
pub struct PreparedCloud {
    /// Downsampled points with normals (and averaged colours when the input had them).
    pub cloud: PointCloud,
    /// Index over `cloud.points`.
    pub tree: KdTree,
    /// One FPFH per point.
    pub features: Vec<Fpfh>,
}

/// Wall time per stage in milliseconds.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct StageTimes {
    /// Voxel downsampling and normals (both clouds).
    pub downsample_normals_ms: f64,
    /// FPFH (both clouds).
    pub fpfh_ms: f64,
    /// Descriptor matching (both ways, shared with FGR) and RANSAC.
    pub ransac_ms: f64,
    /// FGR's tests and optimisation.
    pub fgr_ms: f64,
    /// ICP from each global estimate and the choice between them.
    pub icp_ms: f64,
    /// Everything.
    pub total_ms: f64,
}

/// What a registration found.
#[derive(Debug, Clone)]
pub struct Registration {
    /// Final `target_from_source`.
    pub target_from_source: Iso3,
    /// Share of downsampled source points within the ICP distance of the target.
    pub fitness: f64,
    /// RMSE of those inliers, metres.
    pub inlier_rmse_m: f64,
    /// ICP iterations of the chosen branch.
    pub icp_iterations: usize,
    /// Which global estimate the final pose came from: "ransac" or "fgr".
    pub global_method: &'static str,
    /// RANSAC's estimate, when run.
    pub ransac: Option<GlobalResult>,
    /// FGR's estimate, when run.
    pub fgr: Option<GlobalResult>,
    /// Stage timings.
    pub times: StageTimes,
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// Downsamples and estimates normals (first half of preparation; timed separately by callers).
pub fn downsample_with_normals(
    cloud: &PointCloud,
    hint: NormalHint,
    params: &PipelineParams,
    field: &str,
) -> Result<(PointCloud, KdTree)> {
    cloud
        .validate(field)
        .and_then(|_| check_registrable(&cloud.points, field))?;
    let mut down = voxel_downsample(cloud, params.voxel_m)?;
    check_registrable(&down.points, field).map_err(|e| match e {
        Error::InvalidInput { field, reason } => Error::invalid(
            field,
            format!("after {} m voxel downsampling: {reason}", params.voxel_m),
        ),
        other => other,
    })?;
    let tree = KdTree::new(&down.points)?;
    let prior = down.normals.take();
    let orientation = match (hint, prior.as_deref()) {
        (NormalHint::Viewpoint(v), _) => Orientation::TowardViewpoint(v),
        (NormalHint::Existing, Some(p)) => Orientation::LikePrior(p),
        _ => Orientation::AwayFromCentroid,
    };
    let normals = estimate_normals(&down.points, &tree, &params.normals, orientation)?;
    down.normals = Some(normals);
    Ok((down, tree))
}

/// Adds descriptors to a downsampled cloud.
pub fn with_features(
    cloud: PointCloud,
    tree: KdTree,
    params: &PipelineParams,
) -> Result<PreparedCloud> {
    let normals = cloud
        .normals
        .as_deref()
        .ok_or_else(|| Error::invalid("cloud.normals", "missing; run downsample_with_normals"))?;
    let features = compute_fpfh(&cloud.points, normals, &tree, &params.fpfh)?;
    Ok(PreparedCloud {
        cloud,
        tree,
        features,
    })
}

/// Both halves of preparation.
pub fn prepare(
    cloud: &PointCloud,
    hint: NormalHint,
    params: &PipelineParams,
    field: &str,
) -> Result<PreparedCloud> {
    let (down, tree) = downsample_with_normals(cloud, hint, params, field)?;
    with_features(down, tree, params)
}

/// Registers raw clouds end to end, timing each stage.
pub fn register(
    source: &PointCloud,
    source_hint: NormalHint,
    target: &PointCloud,
    target_hint: NormalHint,
    params: &PipelineParams,
) -> Result<Registration> {
    let t0 = Instant::now();
    let (s, t) = rayon::join(
        || downsample_with_normals(source, source_hint, params, "source"),
        || downsample_with_normals(target, target_hint, params, "target"),
    );
    let ((s_down, s_tree), (t_down, t_tree)) = (s?, t?);
    let prep_ms = ms(t0);
    let t1 = Instant::now();
    let src = with_features(s_down, s_tree, params)?;
    let tgt = with_features(t_down, t_tree, params)?;
    let fpfh_ms = ms(t1);
    let mut reg = register_prepared(&src, &tgt, params)?;
    reg.times.downsample_normals_ms = prep_ms;
    reg.times.fpfh_ms = fpfh_ms;
    reg.times.total_ms = ms(t0);
    Ok(reg)
}

/// Global registration and ICP between two prepared clouds (times of the first two stages are zero).
pub fn register_prepared(
    src: &PreparedCloud,
    tgt: &PreparedCloud,
    params: &PipelineParams,
) -> Result<Registration> {
    if !params.use_ransac && !params.use_fgr {
        return Err(Error::invalid(
            "pipeline_params",
            "enable at least one of RANSAC and FGR",
        ));
    }
    let t_start = Instant::now();
    let (sp, tp) = (&src.cloud.points, &tgt.cloud.points);
    let t2 = Instant::now();
    let matches = match_features(&src.features, &tgt.features)?;
    let ransac_res = if params.use_ransac {
        let corr = matches.forward_by_ratio();
        let grid = OccupancyGrid::new(tp, params.ransac.max_correspondence_m)?;
        // Whole-cloud fitness on at most ~1500 evenly strided source points.
        let step = sp.len().div_ceil(1500).max(1);
        let eval: Vec<Point3> = sp.iter().step_by(step).copied().collect();
        let scoring = Scoring::Fitness {
            source_points: &eval,
            target_grid: &grid,
        };
        let mut r = ransac(sp, tp, &corr, scoring, &params.ransac)?;
        r.fitness = evaluate(
            sp,
            &tgt.tree,
            &r.target_from_source,
            params.ransac.max_correspondence_m,
        );
        Some(r)
    } else {
        None
    };
    let ransac_ms = ms(t2);
    let t3 = Instant::now();
    let fgr_res = if params.use_fgr {
        match fgr(sp, tp, &matches, &params.fgr) {
            Ok(mut r) => {
                r.fitness = evaluate(
                    sp,
                    &tgt.tree,
                    &r.target_from_source,
                    params.fgr.maximum_correspondence_m as f32,
                );
                Some(r)
            }
            // FGR without usable tuples should not sink a RANSAC result.
            Err(e) if ransac_res.is_some() => {
                tracing::debug!(error = %e, "fgr skipped");
                None
            }
            Err(e) => return Err(e),
        }
    } else {
        None
    };
    let fgr_ms = ms(t3);
    let t4 = Instant::now();
    let normals = tgt
        .cloud
        .normals
        .as_deref()
        .ok_or_else(|| Error::invalid("target.normals", "missing"))?;
    // Every candidate start: RANSAC's distinct best few, then FGR's.
    let starts: Vec<(Iso3, &'static str)> = [(&ransac_res, "ransac"), (&fgr_res, "fgr")]
        .into_iter()
        .filter_map(|(g, name)| g.as_ref().map(|g| (g, name)))
        .flat_map(|(g, name)| g.candidates.iter().map(move |t| (*t, name)))
        .collect();
    let refine = |pts: &[Point3], start: &Iso3, p: &IcpParams| -> Result<IcpResult> {
        icp_point_to_plane(pts, tp, normals, &tgt.tree, start, p)
    };
    // Better fit first, then lower RMSE; ties keep the earlier candidate.
    let better = |r: &IcpResult, b: &IcpResult| {
        r.fitness > b.fitness + 1e-9
            || ((r.fitness - b.fitness).abs() <= 1e-9 && r.inlier_rmse_m < b.inlier_rmse_m)
    };
    let pick = |results: Vec<(IcpResult, &'static str)>| {
        results
            .into_iter()
            .fold(None, |best, (r, name)| match best {
                Some((b, n)) if !better(&r, &b) => Some((b, n)),
                _ => Some((r, name)),
            })
    };
    let best = if params.screen_icp_iterations > 0 && starts.len() > 1 {
        let step = sp.len().div_ceil(params.screen_points.max(1)).max(1);
        let sub: Vec<Point3> = sp.iter().step_by(step).copied().collect();
        let screen = IcpParams {
            max_iterations: params.screen_icp_iterations,
            ..params.icp
        };
        let screened = starts
            .par_iter()
            .map(|(t, name)| refine(&sub, t, &screen).map(|r| (r, *name)))
            .collect::<Result<Vec<_>>>()?;
        match pick(screened) {
            Some((r, name)) => Some((refine(sp, &r.target_from_source, &params.icp)?, name)),
            None => None,
        }
    } else {
        let full = starts
            .iter()
            .map(|(t, name)| refine(sp, t, &params.icp).map(|r| (r, *name)))
            .collect::<Result<Vec<_>>>()?;
        pick(full)
    };
    let (icp, name) = best.ok_or_else(|| Error::Internal("no global estimate".into()))?;
    let icp_ms = ms(t4);
    Ok(Registration {
        target_from_source: icp.target_from_source,
        fitness: icp.fitness,
        inlier_rmse_m: icp.inlier_rmse_m,
        icp_iterations: icp.iterations,
        global_method: name,
        ransac: ransac_res,
        fgr: fgr_res,
        times: StageTimes {
            downsample_normals_ms: 0.0,
            fpfh_ms: 0.0,
            ransac_ms,
            fgr_ms,
            icp_ms,
            total_ms: ms(t_start),
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::kabsch::pose_error;
    use crate::geometry::synthetic::{object_model, simulate_view, ViewParams};

    #[test]
    fn recovers_known_poses_under_noise_outliers_and_partial_overlap() {
        let model = object_model(8000, 11);
        let params = PipelineParams::default();
        let mut ok = 0;
        for seed in 0..3 {
            let view = simulate_view(
                &ViewParams {
                    query_points: 6000,
                    ..Default::default()
                },
                100 + seed,
            );
            let r = register(
                &model,
                NormalHint::Existing,
                &view.cloud_in_camera,
                NormalHint::Viewpoint(Point3::origin()),
                &params,
            )
            .unwrap();
            let (deg, m) = pose_error(&r.target_from_source, &view.camera_from_object);
            if deg < 5.0 && m < 0.005 {
                ok += 1;
            }
        }
        assert!(ok >= 3, "{ok}/3 recovered");
    }

    #[test]
    fn degenerate_clouds_are_errors() {
        let p = PipelineParams::default();
        let empty = PointCloud::default();
        let line = PointCloud::from_points(
            (0..50)
                .map(|i| Point3::new(i as f32 * 0.01, 0.0, 0.0))
                .collect(),
        );
        let hint = NormalHint::AwayFromCentroid;
        let e = register(&empty, hint, &line, hint, &p).unwrap_err();
        assert!(e.to_string().contains("source"), "{e}");
        let e = register(&line, hint, &line, hint, &p).unwrap_err();
        assert!(e.to_string().contains("collinear"), "{e}");
        let mut nan = line.clone();
        nan.points[3].y = f32::NAN;
        assert!(register(&nan, hint, &line, hint, &p).is_err());
    }
}
