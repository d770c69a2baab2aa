"""Argument groups shared by several commands (strips, trajectory, sensor, output)."""


def add_strip_args(p, required=True):
    p.add_argument("--strips", nargs="+", required=False, metavar="LAS",
                   help="LAS/LAZ strips (one file per strip, or see --split-by-point-source)")
    p.add_argument("--split-by-point-source", action="store_true", default=None,
                   help="treat each point_source_id inside a file as its own strip (default: files holding "
                        "several ids are split, and said so)")
    # --- inputs helper (issue 16): ad-hoc until the one option schema lands ---
    p.add_argument("--no-split-by-point-source", action="store_false", dest="split_by_point_source", default=None,
                   help="keep each file one strip, whatever point source ids it holds")
    p.add_argument("--split-by-time-gap", type=float, metavar="SECONDS", dest="split_by_time_gap_s", default=None,
                   help="split files whose point source ids are all 0 into flight lines at time gaps longer "
                        "than SECONDS")
    p.add_argument("--vertical-crs", metavar="CRS", default=None,
                   help="datum of the strips' heights when the files do not say it or say it wrong: a vertical "
                        "CRS (EPSG:5703 NAVD88, EPSG:6360 NAVD88 ftUS...) or 'ellipsoidal'")
    # --- end of the inputs helper's block ---
    p.add_argument("--crs", help="CRS of the strips (EPSG:XXXX or WKT), overriding the files'")


def add_trajectory_args(p):
    p.add_argument("--trajectory", metavar="FILE",
                   help="SBET (.out/.sbet; its smrmsg beside it is read too), TerraScan .trj or ASCII trajectory")
    p.add_argument("--trajectory-format", choices=["auto", "sbet", "trj", "ascii"], default=None)
    p.add_argument("--time-system", choices=["auto", "week_seconds", "adjusted_standard"], default=None,
                   help="time system of the LAS GPS time (auto: header global-encoding bit 0)")
    p.add_argument("--gps-week", type=int, default=None,
                   help="GPS week of week-second LAS times when it matters (adjusted standard times carry their own)")
    p.add_argument("--time-offset", type=float, dest="time_offset_s", default=None,
                   help="seconds added to the LAS times before they meet the trajectory (default 0)")
    p.add_argument("--max-gap", type=float, default=None, dest="max_gap_s",
                   help="longest trajectory gap inside a strip, seconds (default 1)")


def add_sensor_args(p):
    p.add_argument("--lever-arm", nargs=3, type=float, metavar=("X", "Y", "Z"),
                   help="lever arm, body frame (x fwd, y right, z down), metres")
    p.add_argument("--mounting", nargs=3, type=float, metavar=("R", "P", "H"),
                   help="a priori scanner mounting roll pitch heading, degrees")
    p.add_argument("--boresight", nargs=3, type=float, metavar=("R", "P", "H"),
                   help="a priori bore-sight roll pitch heading, degrees")


def add_out_arg(p, required=False):
    p.add_argument("--out", metavar="DIR", help="output folder (must not contain inputs)")
    p.add_argument("--overwrite", action="store_true", default=None,
                   help="replace outputs already in --out")


def common_config(args):
    """The overrides the shared groups produce (None values are dropped by load_config)."""
    g = lambda name: getattr(args, name, None)  # noqa: E731
    cfg = {
        "strips": g("strips"),
        "split_by_point_source": g("split_by_point_source"),
        "split_by_time_gap_s": g("split_by_time_gap_s"),
        "vertical_crs": g("vertical_crs"),
        "crs": g("crs"),
        "trajectory": g("trajectory"),
        "trajectory_format": g("trajectory_format"),
        "time_system": g("time_system"),
        "gps_week": g("gps_week"),
        "max_gap_s": g("max_gap_s"),
        "time_offset_s": g("time_offset_s"),
        "lever_arm": g("lever_arm"),
        "mounting_deg": g("mounting"),
        "boresight_deg": g("boresight"),
        "out": g("out"),
        "overwrite": g("overwrite"),
    }
    return {k: v for k, v in cfg.items() if v is not None}
