"""planes: tie planes in the strip overlaps -> DIR/planes.gpkg (layer tie_planes) and the
geometry check on the console.

With --trajectory the points come from the reconstruction (points outside the trajectory
left out) with per-point accuracies propagated from the configured sigmas: the same planes
``calibrate`` would use. Without it the strips' coordinates are used as they are and every
point gets the default accuracy (PlaneParams: 0.05 m horizontal, 0.03 m vertical).
"""

import numpy as np

from ...core.io.staging import OutputStaging
from .. import stages
from ..inputs import input_files, load_inputs, require


NAME = "planes"
HELP = ("find tie planes (automatic, regions, control) in the strip overlaps; write planes.gpkg and print "
        "the geometry check")


def run(cfg, progress):
    from ...core.io.vectors import write_planes_gpkg
    from ...core.planes.check import geometry_check
    from ...core.planes.model import PlaneParams

    require(cfg, "strips", "out")
    with OutputStaging(cfg["out"], inputs=input_files(cfg), overwrite=cfg["overwrite"]) as st:
        st.refuse_existing(["planes.gpkg"])   # before the work
        progress.update(0.0, "reading strips")
        inputs = load_inputs(cfg, progress.sub(0.0, 0.2), need_trajectory=bool(cfg["trajectory"]),
                             thin=cfg["planes"]["thin_cell_m"])
        frame = stages.strips_frame(inputs.strips, inputs.crs)
        if cfg["trajectory"]:
            points = stages.reconstruct_all(cfg, inputs, frame, progress.sub(0.2, 0.35))
            found = stages.find_planes(cfg, inputs, points, frame, progress.sub(0.35, 0.95))
            accuracy = "per point, propagated from the trajectory and the configured sigmas"
        else:
            found = stages.find_planes(cfg, inputs, None, frame, progress.sub(0.2, 0.95))
            params = PlaneParams()
            accuracy = (f"default for every point ({params.default_sigma_xy_m} m horizontal, "
                        f"{params.default_sigma_z_m} m vertical): give --trajectory for per-point accuracies")
        names = [s.name for s in inputs.strips]
        check = geometry_check(found, len(inputs.strips), names)
        write_planes_gpkg(st.path("planes.gpkg"), found, frame, inputs.crs.wkt, names)
        progress.update(1.0, f"{len(found)} tie planes")
    return {"command": NAME, "out": st.out_dir, "n_planes": len(found), "path": st.final("planes.gpkg"),
            "point_accuracy": accuracy, "geometry_check": check,
            "frame": {"lat0_deg": float(np.degrees(frame.lat0)), "lon0_deg": float(np.degrees(frame.lon0)),
                      "h0_m": float(frame.h0)},
            "warnings": list(inputs.warnings) + list(check["warnings"]), "notes": st.notes}


def summary(result):
    from ...core.planes.check import format_geometry_check

    return "\n".join([f"{result['n_planes']} tie planes -> {result['path']}",
                      f"point accuracy: {result['point_accuracy']}",
                      format_geometry_check(result["geometry_check"])])
