"""qc: overlap height-difference rasters and statistics per strip pair (no trajectory needed)."""

import os

from ...core.io.staging import OutputStaging
from ..inputs import input_files, require
from ..stages import qc_pairs
from ._common import add_options, options_from_args

NAME = "qc"
HELP = "overlap QC: height-difference GeoTIFFs and statistics for every overlapping strip pair"


def add_arguments(p):
    add_options(p, NAME)


def config_from_args(args):
    return options_from_args(args, NAME)


def run(cfg, progress):
    from ...core.io import las as lasio
    from ...core.io.thin import GridThinner

    require(cfg, "strips", "out")
    warnings = []
    with OutputStaging(cfg["out"], inputs=input_files(cfg), overwrite=cfg["overwrite"]) as st:
        # thinned as calibrate reads them (the same "before" statistics; memory bounded for any size)
        cell = cfg["planes"]["thin_cell_m"]
        strips = lasio.read_strips(cfg["strips"], split_by_point_source=cfg["split_by_point_source"],
                                   crs=cfg["crs"], progress=progress.sub(0.0, 0.3),
                                   thin=GridThinner(cell) if cell else None,
                                   near_others=bool(cell) and not cfg["split_by_point_source"])
        if not (cfg["crs"] or any(s.crs_wkt for s in strips)):
            warnings.append("the strips carry no CRS: heights compared in the files' own coordinates, "
                            "rasters written without a CRS")
        pairs = qc_pairs(cfg, strips, None, st, progress.sub(0.3, 1.0))
    for q in pairs:
        q["before"] = st.final(os.path.relpath(q["before"], st.staging))
        q["stats_before"]["path"] = q["before"]
    return {"command": NAME, "out": st.out_dir, "outputs": {"qc": pairs}, "warnings": warnings, "notes": st.notes}


def summary(result):
    lines = ["pair                          mean_m    rms_m   sigmaMAD_m"]
    for q in result["outputs"]["qc"]:
        s = q["stats_before"]
        lines.append(f"{q['pair'][0] + ' / ' + q['pair'][1]:28s} {s['mean_m']:+8.3f} {s['rms_m']:8.3f} {s['sigma_mad_m']:8.3f}")
    for w in result.get("warnings", []):
        lines.append(f"warning: {w}")
    return "\n".join(lines)
