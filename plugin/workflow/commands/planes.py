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
from ._common import add_out_arg, add_strip_args, add_trajectory_args, common_config

NAME = "planes"
HELP = ("find tie planes (automatic, regions, control) in the strip overlaps; write planes.gpkg and print "
        "the geometry check")


def add_arguments(p):
    add_strip_args(p)
    add_trajectory_args(p)
    add_out_arg(p)
    p.add_argument("--planes", choices=["auto", "regions", "both"], dest="plane_source",
                   help="plane source (default auto; --regions alone means both)")
    p.add_argument("--regions", metavar="FILE", help="polygons (GeoPackage/shapefile/GeoJSON) around planar surfaces")
    p.add_argument("--height-range", nargs=2, type=float, metavar=("ZMIN", "ZMAX"),
                   help="only region points between these heights (strip CRS), m")
    p.add_argument("--control", metavar="FILE", help="control planes file (JSON/CSV)")
    p.add_argument("--control-mode", choices=["weighted", "fixed"], help="hold control planes fixed or weight them")
    p.add_argument("--max-sigma", type=float, dest="max_sigma_m", help="largest plane sigma0, m (default 0.15)")
    p.add_argument("--min-points", type=int, help="fewest points of a plane per strip (default 30)")
    p.add_argument("--min-extent", type=float, dest="min_extent_m", help="smallest plane width, m (default 2)")


def config_from_args(args):
    cfg = common_config(args)
    g = lambda name: getattr(args, name, None)  # noqa: E731
    planes = {"source": g("plane_source"), "regions": g("regions"), "control": g("control"),
              "control_mode": g("control_mode"), "max_sigma_m": g("max_sigma_m"), "min_points": g("min_points"),
              "min_extent_m": g("min_extent_m"),
              "height_range": list(args.height_range) if g("height_range") else None}
    planes = {k: v for k, v in planes.items() if v is not None}
    if g("regions") and not g("plane_source"):
        planes["source"] = "both"
    if planes:
        cfg["planes"] = planes
    return cfg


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
            "warnings": list(inputs.warnings) + list(check["warnings"])}


def summary(result):
    from ...core.planes.check import format_geometry_check

    return "\n".join([f"{result['n_planes']} tie planes -> {result['path']}",
                      f"point accuracy: {result['point_accuracy']}",
                      format_geometry_check(result["geometry_check"])])
