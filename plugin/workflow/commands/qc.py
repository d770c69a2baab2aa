"""qc: overlap height-difference rasters and statistics per strip pair (no trajectory needed)."""

import os

from ...core.io.staging import OutputStaging
from ..inputs import file_warnings, input_files, read_strips, require
from ..stages import QcPoints, no_pair_reason, overlap_sample, qc_pairs, qc_rows


NAME = "qc"
HELP = "overlap QC: height-difference GeoTIFFs and statistics for every overlapping strip pair"


def run(cfg, progress):
    from ...core import qc
    from ...core.errors import GeometryError

    require(cfg, "strips", "out")
    with OutputStaging(cfg["out"], inputs=input_files(cfg), overwrite=cfg["overwrite"]) as st:
        # thinned as calibrate reads them (the same "before" statistics; memory bounded for any size)
        strips = read_strips(cfg, progress=progress.sub(0.0, 0.3), thin=cfg["planes"]["thin_cell_m"])
        warnings = file_warnings(strips)
        if not (cfg["crs"] or any(s.crs_wkt for s in strips)):
            warnings.append("the strips carry no CRS: heights compared in the files' own coordinates, "
                            "rasters written without a CRS")
        if not qc.overlap_pairs(*overlap_sample(strips, cfg)):   # before any raster
            raise GeometryError(no_pair_reason(strips, cfg))
        strips = [QcPoints.of(s, r) for s, r in zip(strips, qc_rows(cfg, strips))]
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
