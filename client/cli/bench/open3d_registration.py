"""Open3D side of `sa6d bench registration --open3d`.

Runs the same pipeline as the Rust side (voxel downsample + normals, FPFH, RANSAC, FGR, ICP from
both global estimates keeping the better fit) on the PLY files the Rust command wrote, in the
requested direction(s), and prints one JSON object per trial and direction on stdout. Timings
exclude file reading. Thread count comes from OMP_NUM_THREADS, set by the caller.
"""

import argparse
import json
import time

import numpy as np
import open3d as o3d

reg = o3d.pipelines.registration


def prepare(cloud, voxel, normal_radius, fpfh_radius, camera_cloud):
    down = cloud.voxel_down_sample(voxel)
    down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=normal_radius, max_nn=30))
    if camera_cloud:
        # The query is a depth-camera cloud in the camera frame: the sensor sits at the origin.
        down.orient_normals_towards_camera_location(np.zeros(3))
    # A model read with normals keeps their orientation through voxel_down_sample and
    # estimate_normals (Open3D flips new normals to agree with existing ones).
    return down


def run(src, tgt, src_is_query, a, seed):
    o3d.utility.random.seed(seed)
    t0 = time.perf_counter()
    s = prepare(src, a.voxel, a.normal_radius, a.fpfh_radius, src_is_query)
    t = prepare(tgt, a.voxel, a.normal_radius, a.fpfh_radius, not src_is_query)
    t1 = time.perf_counter()
    param = o3d.geometry.KDTreeSearchParamHybrid(radius=a.fpfh_radius, max_nn=100)
    fs = reg.compute_fpfh_feature(s, param)
    ft = reg.compute_fpfh_feature(t, param)
    t2 = time.perf_counter()
    dist = 1.5 * a.voxel
    ransac = reg.registration_ransac_based_on_feature_matching(
        s, t, fs, ft, True, dist,
        reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
         reg.CorrespondenceCheckerBasedOnDistance(dist)],
        reg.RANSACConvergenceCriteria(a.ransac_iterations, a.ransac_confidence))
    t3 = time.perf_counter()
    option = reg.FastGlobalRegistrationOption(
        division_factor=1.4, use_absolute_scale=False, decrease_mu=True,
        maximum_correspondence_distance=a.fgr_max_corr, iteration_number=64,
        tuple_scale=0.95, maximum_tuple_count=1000, tuple_test=True)
    fgr = reg.registration_fgr_based_on_feature_matching(s, t, fs, ft, option)
    t4 = time.perf_counter()
    best = None
    for name, g in (("ransac", ransac), ("fgr", fgr)):
        r = reg.registration_icp(
            s, t, a.icp_dist, g.transformation,
            reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=a.icp_dist)),
            reg.ICPConvergenceCriteria(max_iteration=a.icp_iterations))
        key = (r.fitness, -r.inlier_rmse)
        if best is None or key > best[0]:
            best = (key, name, r)
    t5 = time.perf_counter()
    ms = lambda x, y: (y - x) * 1e3
    return {
        "target_from_source": best[2].transformation.tolist(),
        "fitness": best[2].fitness,
        "inlier_rmse": best[2].inlier_rmse,
        "global": best[1],
        "downsample_normals_ms": ms(t0, t1),
        "fpfh_ms": ms(t1, t2),
        "ransac_ms": ms(t2, t3),
        "fgr_ms": ms(t3, t4),
        "icp_ms": ms(t4, t5),
        "total_ms": ms(t0, t5),
    }


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--dir", required=True)
    p.add_argument("--trials", type=int, required=True)
    p.add_argument("--voxel", type=float, required=True)
    p.add_argument("--normal-radius", type=float, required=True)
    p.add_argument("--fpfh-radius", type=float, required=True)
    p.add_argument("--ransac-iterations", type=int, default=100000)
    p.add_argument("--ransac-confidence", type=float, default=0.999)
    p.add_argument("--fgr-max-corr", type=float, default=0.025)
    p.add_argument("--icp-dist", type=float, required=True)
    p.add_argument("--icp-iterations", type=int, default=30)
    p.add_argument("--directions", default="model_to_query,query_to_model")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    model = o3d.io.read_point_cloud(f"{a.dir}/model.ply")
    for i in range(a.trials):
        query = o3d.io.read_point_cloud(f"{a.dir}/query_{i:03d}.ply")
        for d in a.directions.split(","):
            if d == "model_to_query":
                out = run(model, query, False, a, a.seed + i)
            else:
                out = run(query, model, True, a, a.seed + i)
            out.update({"trial": i, "direction": d})
            print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
