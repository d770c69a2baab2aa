"""planes: tie planes in the strip overlaps -> DIR/planes.gpkg (layer tie_planes) and the
geometry check on the console.

With --trajectory the points come from the reconstruction (points outside the trajectory
left out) with per-point accuracies propagated from the configured sigmas: the same planes
``calibrate`` would use. Without it the strips' coordinates are used as they are and every
point gets the default accuracy (PlaneParams: 0.05 m horizontal, 0.03 m vertical).
"""

import numpy as np

from .. import stages
from ...core.io.staging import OutputStaging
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


def strip_frame(strips, crs):
    """Frame L at the block centre: the mean of the strips' centres (through ECEF)."""
    from ...core.errors import GeometryError
    from ...core.geo.frames import LocalFrame
    from ...core.geo.ellipsoid import ecef_to_geodetic

    centres = [crs.to_ecef([s.x.mean()], [s.y.mean()], [s.z.mean()])[0] for s in strips if s.n]
    if not centres:
        raise GeometryError("the strips hold no points")
    lat, lon, h = ecef_to_geodetic(np.mean(centres, axis=0)[None])
    return LocalFrame(float(lat[0]), float(lon[0]), float(h[0]))


def planes_without_trajectory(cfg, inputs, progress):
    """Auto/region/control planes from the strips' own coordinates with the default accuracies."""
    from ...core.planes.control import attach_control, read_control_planes
    from ...core.planes.match import combine_planes, extract_planes
    from ...core.planes.model import PlaneParams
    from ...core.planes.regions import planes_from_regions
    from ...core.errors import GeometryError

    strips = inputs.strips
    frame = strip_frame(strips, inputs.crs)
    progress.update(0.0, "strips into the block frame")
    xyz = [frame.from_ecef(inputs.crs.to_ecef(s.x, s.y, s.z)) for s in strips]
    params = PlaneParams.from_config(cfg["planes"])
    names = [s.name for s in strips]
    src = cfg["planes"]["source"]
    auto = region = control = []
    if src in ("auto", "both"):
        auto = extract_planes(xyz, None, params, progress.sub(0.05, 0.85))
    if src in ("regions", "both"):
        region = planes_from_regions(cfg["planes"]["regions"], xyz, [np.column_stack([s.x, s.y]) for s in strips],
                                        inputs.crs.wkt, height_range=cfg["planes"]["height_range"], params=params,
                                        z_crs=[s.z for s in strips], strip_names=names,
                                        progress=progress.sub(0.85, 0.9))
    if cfg["planes"]["control"]:
        ctl = read_control_planes(cfg["planes"]["control"], frame, inputs.crs.wkt,
                                     fixed=True if cfg["planes"]["control_mode"] == "fixed" else None)
        control = attach_control(ctl, xyz, params, [np.column_stack([s.x, s.y]) for s in strips], names,
                                    progress.sub(0.9, 0.95))
    found = combine_planes(xyz, control, region, auto)
    if not found:
        raise GeometryError(
            "no tie planes found in the strip overlaps: the strips may not overlap, or the scene has no planar "
            f"surfaces within planes.max_sigma_m = {cfg['planes']['max_sigma_m']} m; draw regions or relax it")
    return found, frame


def run(cfg, progress):
    from ...core.io.vectors import write_planes_gpkg
    from ...core.planes.check import geometry_check
    from ...core.planes.model import PlaneParams

    stages.require(cfg, "strips", "out")
    with OutputStaging(cfg["out"], inputs=stages.input_files(cfg), overwrite=cfg["overwrite"]) as st:
        st.refuse_existing(["planes.gpkg"])   # before the work
        progress.update(0.0, "reading strips")
        inputs = stages.load_inputs(cfg, progress.sub(0.0, 0.2), need_trajectory=bool(cfg["trajectory"]))
        if cfg["trajectory"]:
            obs = stages.reconstruct_all(cfg, inputs, progress.sub(0.2, 0.35))
            frame = stages.block_frame(obs)
            found = stages.find_planes(cfg, inputs, obs, frame, progress.sub(0.35, 0.95))
            accuracy = "per point, propagated from the trajectory and the configured sigmas"
        else:
            found, frame = planes_without_trajectory(cfg, inputs, progress.sub(0.2, 0.95))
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
