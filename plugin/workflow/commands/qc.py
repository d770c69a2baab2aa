"""qc: overlap height-difference rasters and statistics per strip pair (no trajectory needed)."""

import os

import numpy as np

from .. import stages
from ...core.io.staging import OutputStaging
from ._common import add_out_arg, add_strip_args, common_config

NAME = "qc"
HELP = "overlap QC: height-difference GeoTIFFs and statistics for every overlapping strip pair"


def add_arguments(p):
    add_strip_args(p)
    add_out_arg(p)
    p.add_argument("--cell-size", type=float, help="raster cell size, m (default 2)")


def config_from_args(args):
    cfg = common_config(args)
    if args.cell_size is not None:
        cfg["qc"] = {"cell_size_m": args.cell_size}
    return cfg


def run(cfg, progress):
    from ...core.io import las as lasio

    stages.require(cfg, "strips", "out")
    warnings = []
    with OutputStaging(cfg["out"], inputs=stages.input_files(cfg), overwrite=cfg["overwrite"]) as st:
        strips = lasio.read_strips(cfg["strips"], split_by_point_source=cfg["split_by_point_source"],
                                   crs=cfg["crs"], progress=progress.sub(0.0, 0.3))
        if not (cfg["crs"] or any(s.crs_wkt for s in strips)):
            warnings.append("the strips carry no CRS: heights compared in the files' own coordinates, "
                            "rasters written without a CRS")
        pairs = qc_pairs(cfg, strips, None, st, progress.sub(0.3, 1.0))
    for q in pairs:
        q["before"] = st.final(os.path.relpath(q["before"], st.staging))
        q["stats_before"]["path"] = q["before"]
    return {"command": NAME, "out": st.out_dir, "outputs": {"qc": pairs}, "warnings": warnings}


def read_for_qc(paths, cfg, inputs):
    """Re-read corrected files as strips (same splitting and CRS as the inputs)."""
    from ...core.io import las as lasio

    return lasio.read_strips(paths, split_by_point_source=cfg["split_by_point_source"], crs=inputs.crs.wkt)


def qc_pairs(cfg, strips, corrected, st, progress):
    """Height differences for every overlapping pair; ``corrected`` (same order) adds 'after'."""
    from ...core import qc

    names = [s.name for s in strips]
    step = [max(1, s.n // 200000) for s in strips]
    xy = [np.column_stack([s.x[::k], s.y[::k]]) for s, k in zip(strips, step)]
    pairs = [(p.i, p.j) for p in qc.overlap_pairs(xy, names)]
    crs_wkt = cfg["crs"] or next((s.crs_wkt for s in strips if s.crs_wkt), None)
    cell = cfg["qc"]["cell_size_m"]
    out = []
    for k, (i, j) in enumerate(pairs):
        progress.check()
        tag = f"{names[i]}__{names[j]}".replace("#", "_")
        item = {"pair": [names[i], names[j]]}
        item["before"] = st.path(os.path.join("qc", f"dz_before_{tag}.tif"))
        item["stats_before"] = qc.height_difference(strips[i].xyz(), strips[j].xyz(), cell, item["before"], crs_wkt)
        if corrected is not None:
            item["after"] = st.path(os.path.join("qc", f"dz_after_{tag}.tif"))
            item["stats_after"] = qc.height_difference(corrected[i].xyz(), corrected[j].xyz(), cell,
                                                       item["after"], crs_wkt)
        out.append(item)
        progress.update((k + 1) / max(len(pairs), 1), f"QC {names[i]} / {names[j]}")
    return out


def summary(result):
    lines = ["pair                          mean_m    rms_m   sigmaMAD_m"]
    for q in result["outputs"]["qc"]:
        s = q["stats_before"]
        lines.append(f"{q['pair'][0] + ' / ' + q['pair'][1]:28s} {s['mean_m']:+8.3f} {s['rms_m']:8.3f} {s['sigma_mad_m']:8.3f}")
    for w in result.get("warnings", []):
        lines.append(f"warning: {w}")
    return "\n".join(lines)
