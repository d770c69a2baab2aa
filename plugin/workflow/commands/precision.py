"""precision: the seed's laboratory analysis of range and scan-angle precision (issue 19):
precision.json, a PDF and the set-up fragment with the calibration's a priori sigmas."""

import os
from datetime import datetime, timezone

import numpy as np

from ...core.errors import ConfigError, InputError
from ...core.io.staging import OutputStaging, atomic_write_json


NAME = "precision"
HELP = ("range and scan-angle precision from repeated measurements of fixed targets (the seed's laboratory "
        "test): per-target statistics, the means, what follows for the calibration and its a priori sigmas")
OUTPUTS = ("precision.json", "precision_report.pdf", "precision_setup.json")
SETUP_OUT = "setup_with_precision.json"
_LAS = (".las", ".laz")


def _kind(path):
    from ...core.io.observations import csv_kind

    if path.lower().endswith(_LAS):
        return "las"
    return csv_kind(path)


def _read(cfg, progress):
    """RawObservations or a TargetTable of the inputs, and [(path, kind, samples)]."""
    from ...core.io.observations import concat, read_observations, read_target_table

    p = cfg["precision"]
    files = p["inputs"]
    kinds = [_kind(f) for f in files]
    if "targets" in kinds:
        if len(files) > 1:
            raise InputError(f"{files[kinds.index('targets')]} is a table of per-target results; give it alone "
                             "(tables and samples, or two tables, are not combined)")
        table = read_target_table(files[0])
        return None, table, [(files[0], "per-target table", None)]
    if p["targets"] == "polygons" and "las" not in kinds:
        raise ConfigError("precision.targets", "polygons select points of LAS/LAZ inputs; an observation CSV has "
                                               "no coordinates: use its target column or clustering")
    parts, listing = [], []
    csvs = [f for f, k in zip(files, kinds) if k == "observations"]
    for k, f in enumerate(csvs):
        parts.append(read_observations(f, progress.sub(k / len(files), (k + 1) / len(files))))
        listing.append((f, "observations (CSV)", parts[-1].n))
    las = [f for f, k in zip(files, kinds) if k == "las"]
    if las:
        part = _from_las(cfg, las, progress.sub(len(csvs) / len(files), 1.0))
        parts.append(part)
        counts = np.bincount(part.file_index, minlength=len(part.sources))
        listing += [(f, "LAS, reconstructed", int(n)) for f, n in zip(part.sources, counts)]
    return concat(parts), None, listing


def _scales_m(strip, crs):
    """The strip's x, y, z scales in metres (a geographic CRS's degrees at the points' latitude)."""
    sx, sy, sz = (float(s) for s in strip.info.scales)
    srs = crs.srs
    if srs.IsGeographic():
        lat = np.radians(float(np.median(strip.y)))
        deg = np.pi / 180.0 * 6378137.0
        return sx * deg * np.cos(lat), sy * deg, sz * (srs.GetLinearUnits() if srs.IsCompound() else 1.0)
    unit = srs.GetLinearUnits() or 1.0
    return sx * unit, sy * unit, sz * unit


def _from_las(cfg, paths, progress):
    from ...core.precision import from_reconstruction
    from ..inputs import load_inputs
    from ..stages import reconstruct_observations

    if not cfg.get("trajectory"):
        raise ConfigError("trajectory", f"{os.path.basename(paths[0])} is a LAS/LAZ file: its range and scan angle "
                                        "are reconstructed with the trajectory; give --trajectory (and the "
                                        "scanner's --mounting and --lever-arm)")
    las_cfg = dict(cfg, strips=list(paths), split_by_point_source=False)
    inputs = load_inputs(las_cfg, progress.sub(0.0, 0.3))
    obs = reconstruct_observations(las_cfg, inputs, progress.sub(0.3, 0.8))
    labels, ids = None, None
    if cfg["precision"]["targets"] == "polygons":
        labels, ids = _polygon_labels(cfg["precision"]["polygons"], inputs, progress)
    out = from_reconstruction(obs, inputs.strips, inputs.sensor, [_scales_m(s, inputs.crs) for s in inputs.strips],
                              labels, ids)
    out.notes = list(inputs.warnings) + out.notes
    return out


def _polygon_labels(path, inputs, progress):
    """Per strip the index of the polygon each point lies in (-1: none) and the polygons' ids (a
    name/label/id field's value, else the feature id)."""
    from ...core.io.vectors import read_polygons
    from ...core.planes.regions import points_in_polygon

    polys = read_polygons(path, inputs.crs.wkt, progress)
    ids = []
    for p in polys:
        tid = p.get("name")
        ids.append(tid if tid not in (None, "") else p["fid"])
    if len(set(map(str, ids))) != len(ids):
        ids = [f"{p['layer']}:{p['fid']}" for p in polys]
    labels = []
    for s in inputs.strips:
        lab = np.full(s.n, -1, dtype=np.int64)
        xy = np.column_stack([s.x, s.y])
        for k, p in enumerate(polys):
            inside = points_in_polygon(xy, p["rings"]) & (lab < 0)
            lab[inside] = k
        labels.append(lab)
    return labels, ids


def _carry(setup_path, fragment):
    """The set-up at ``setup_path`` (validated, its paths absolute) with the fragment's sigmas."""
    from ...core.config import load_config
    from ...core.precision import carry_into

    base = load_config(setup_path)
    return load_config(carry_into(base, fragment))


def run(cfg, progress):
    from ...core.precision import PrecisionOptions, analyse, from_table
    from ...core.report.context import library_versions
    from ...core.report.precision import PrecisionReport, write_precision_report

    p = cfg["precision"]
    if not p["inputs"]:
        raise ConfigError("precision.inputs", "missing: give --input FILE... (observation CSV, table or LAS/LAZ)")
    if not cfg.get("out"):
        raise ConfigError("out", "missing: give --out DIR (or 'out' in the --config file)")
    if p["targets"] == "polygons" and not p["polygons"]:     # this command's only: the set-up stays valid
        raise ConfigError("precision.polygons", "the targets are to come from polygons but no polygon file is given")
    extra = [cfg.get("trajectory"), p.get("polygons"), p.get("setup")]
    inputs = list(p["inputs"]) + [f for f in extra if f]
    names = list(OUTPUTS) + ([SETUP_OUT] if p.get("setup") else [])
    with OutputStaging(cfg["out"], inputs=inputs, overwrite=cfg["overwrite"]) as st:
        st.refuse_existing(names)
        options = PrecisionOptions.from_config(p)
        obs, table, listing = _read(cfg, progress.sub(0.0, 0.5))
        result = from_table(table, options) if table is not None else analyse(obs, options, progress.sub(0.5, 0.7))
        setup = _carry(p["setup"], result.fragment) if p.get("setup") else None
        doc = result.json()
        atomic_write_json(st.path("precision.json"), doc, indent=2)
        atomic_write_json(st.path("precision_setup.json"), result.fragment, indent=2)
        if setup is not None:
            atomic_write_json(st.path(SETUP_OUT), setup, indent=2, sort_keys=True)
        report = PrecisionReport(result=result, project=os.path.basename(os.path.normpath(cfg["out"])),
                                 created=datetime.now(timezone.utc).isoformat(timespec="seconds"),
                                 inputs=listing, software=library_versions(),
                                 outputs={"fragment": "precision_setup.json", "setup": SETUP_OUT if setup else None})
        pages = write_precision_report(st.path("precision_report.pdf"), report, progress.sub(0.7, 1.0))
    outputs = {"json": st.final("precision.json"), "report": st.final("precision_report.pdf"),
               "setup_fragment": st.final("precision_setup.json"),
               "setup": st.final(SETUP_OUT) if setup is not None else None, "report_pages": pages}
    return {"command": NAME, "out": st.out_dir, "outputs": outputs, "precision": doc,
            "warnings": list(result.warnings), "notes": st.notes}


def summary(result):
    d = result["precision"]
    lines = ["target            n  outl    Rmean_m   STD_R_m    Amean_deg   STD_A_deg"]
    f = lambda v, fmt: "–" if v is None else format(v, fmt)  # noqa: E731
    for t in d["targets"]:
        lines.append(f"{str(t['id'])[:12]:12s} {f(t['n'], '6d')} {f(t['outliers'], '5d')} "
                     f"{f(t['range_mean_m'], '10.3f')} {f(t['range_std_m'], '9.4f')} "
                     f"{f(t['angle_mean_deg'], '12.4f')} {f(t['angle_std_deg'], '11.6f')}")
    lines.append(f"mean STD_R {f(d['mean_range_std_m'], '.4f')} m, mean STD_A {f(d['mean_angle_std_deg'], '.6f')} deg"
                 f" ({d['n_targets']} targets, from the {d['targets_from']})")
    c = d["conclusion"]
    lines += [f"  {c['range']}", f"  {c['scan_angle']}"] + [f"  {t}" for t in c["dependence"]]
    o = result["outputs"]
    lines.append(f"written: {o['json']}, {o['report']} ({o['report_pages']} pages), {o['setup_fragment']}"
                 + (f", {o['setup']}" if o.get("setup") else ""))
    for w in result.get("warnings", []):
        lines.append(f"warning: {w}")
    return "\n".join(lines)
