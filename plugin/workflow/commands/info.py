"""info: what StripCal reads in LAS/LAZ files (header, CRS and units, times, lines, extent, density)."""

import json
import os

from ...core.errors import StripCalError
from ._common import add_options, options_from_args


NAME = "info"
#: arguments of this command that are no set-up option: the files (positional) and the output format
OWN_ARGUMENTS = ("files", "json")
HELP = ("what StripCal reads in LAS/LAZ files: version, point format and count, CRS and units, GPS time range "
        "and system, point source ids, bounds, scan angles, density; --json for the same as JSON")


def add_arguments(p):
    p.add_argument("files", nargs="*", metavar="FILE", help="LAS/LAZ files")
    p.add_argument("--json", action="store_true", help="print the facts as JSON ({\"files\": [...]})")
    add_options(p, NAME)      # --crs, --vertical-crs


def config_from_args(args):
    cfg = options_from_args(args, NAME)
    if args.files:
        cfg["strips"] = list(args.files)
    return cfg


def file_facts(summary, crs=None, vertical=None):
    """The JSON of one file (the issue's format) from a :class:`~.pointcloud.LasSummary`."""
    from ...core.geo.crs import crs_facts
    from ...core.io.las import crs_name

    info = summary.info
    wkt = crs or info.crs_wkt
    units = {"horizontal_unit": None, "vertical_unit": None}
    extra = {}
    if wkt:
        try:
            f = crs_facts(wkt, vertical)
            units = {"horizontal_unit": f["horizontal_unit"], "vertical_unit": f["vertical_unit"]}
            extra = {"heights": f["heights"], "crs_kind": f["kind"], "unit_warnings": f["warnings"]}
        except StripCalError as exc:
            extra = {"heights": None, "crs_kind": None, "unit_warnings": [str(exc)]}
    t = summary.gps_time
    return {
        "path": os.path.abspath(info.path),
        "version": info.version,
        "point_format": int(info.point_format),
        "n_points": int(summary.n_points),
        "crs_wkt": wkt,
        "crs_name": crs_name(wkt) if wkt else None,
        **units,
        "gps_time": None if t is None else {"min": t[0], "max": t[1], "system": summary.time_system},
        "point_source_ids": {str(k): v for k, v in summary.point_source_ids.items()},
        "scanner_channels": (None if summary.scanner_channels is None
                             else {str(k): v for k, v in summary.scanner_channels.items()}),
        "bounds": None if summary.bounds is None else list(summary.bounds),
        "scan_angle_deg": None if summary.scan_angle_deg is None else list(summary.scan_angle_deg),
        "density_per_m2": summary.density_per_m2,
        # beyond the format: where the CRS came from, and what reading found
        "crs_source": "--crs" if crs else (info.crs_source or None),
        **extra,
        "compressed": bool(info.compressed),
        "laz_backend": info.laz_backend or None,
        "non_finite_gps_times": int(summary.non_finite_times),
        "outside_header_bounds": int(summary.outside_bounds),
        "warnings": list(info.warnings),
    }


def run(cfg, progress):
    from ...core.io.las import crs_to_wkt, summarize

    files = cfg["strips"]
    if not files:
        from ...core.errors import ConfigError

        raise ConfigError("strips", "missing: give the LAS/LAZ files (python3 -m plugin.cli info FILE...)")
    crs = crs_to_wkt(cfg["crs"]) if cfg["crs"] else None
    out, failed = [], 0
    for k, path in enumerate(files):
        progress.check()
        try:
            s = summarize(path, crs=crs, progress=progress.sub(k / len(files), (k + 1) / len(files)))
            out.append(file_facts(s, crs, cfg["vertical_crs"]))
        except StripCalError as exc:
            failed += 1
            out.append({"path": os.path.abspath(os.fspath(path)), "error": str(exc)})
    return {"command": NAME, "files": out, "exit_code": 2 if failed else 0,
            "warnings": [f"{f['path']}: cannot be read" for f in out if "error" in f]}


def json_output(result):
    """What --json prints."""
    return json.dumps({"files": result["files"]}, indent=2)


def _range(r, fmt):
    return "-" if r is None else f"{r[0]:{fmt}} .. {r[1]:{fmt}}"


def summary(result):
    lines = []
    for f in result["files"]:
        lines.append(f["path"])
        if "error" in f:
            lines.append(f"  ERROR: {f['error']}")
            continue
        t = f["gps_time"]
        ids = f["point_source_ids"]
        id_text = ", ".join(f"{k}: {v:,}" for k, v in list(ids.items())[:12]) + (" ..." if len(ids) > 12 else "")
        b = f["bounds"]
        lines += [
            f"  LAS {f['version']}, point format {f['point_format']}, {f['n_points']:,} points"
            + (f" (LAZ, {f['laz_backend']})" if f["compressed"] else ""),
            f"  CRS: {f['crs_name'] or 'none'}" + (f" (from the {f['crs_source']})" if f["crs_source"] else ""),
            ("  units: unknown (no CRS)" if not f["horizontal_unit"] else
             f"  units: x, y in {f['horizontal_unit']}, heights in {f['vertical_unit']}"
             + (f" ({f['heights']})" if f.get("heights") else "")),
            "  GPS time: " + ("none (this point format has no GPS time)" if t is None else
                              f"{t['min']:.3f} .. {t['max']:.3f} s ({t['system']})"),
            f"  point source ids: {id_text or '-'}",
            *([] if f.get("scanner_channels") is None else
              ["  scanner channels: " + (", ".join(f"{k}: {v:,}" for k, v in f["scanner_channels"].items()) or "-")
               + (" (several scanners: calibrate and correct each channel's points on their own)"
                  if len(f["scanner_channels"]) > 1 else "")]),
            "  bounds: " + ("-" if b is None else f"x {b[0]:.3f} .. {b[3]:.3f}, y {b[1]:.3f} .. {b[4]:.3f}, "
                                                  f"z {b[2]:.3f} .. {b[5]:.3f}"),
            f"  scan angle: {_range(f['scan_angle_deg'], '.1f')} deg",
            "  density: " + ("-" if f["density_per_m2"] is None else f"{f['density_per_m2']:.3g} points/m2"),
        ]
        if f["non_finite_gps_times"]:
            lines.append(f"  NaN/infinite GPS times: {f['non_finite_gps_times']:,}")
        if f["outside_header_bounds"]:
            lines.append(f"  points outside the header bounds: {f['outside_header_bounds']:,}")
        for w in f["warnings"] + f.get("unit_warnings", []):
            lines.append(f"  warning: {w}")
    return "\n".join(lines)
