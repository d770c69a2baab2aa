"""apply: the production step - a finished calibration applied to (other) strips."""

import os

from ...core.io.staging import OutputStaging
from ..calibration_file import read_calibration, sensor_from_json
from ..inputs import input_files, require
from ..stages import correct_all, corrected_names, correction_warnings, prestart_correction


NAME = "apply"
HELP = "apply a calibration.json to strips: re-georeference every point, write corrected LAS/LAZ"


def run(cfg, progress):
    require(cfg, "calibration", "strips", "trajectory", "out")
    notes = []
    doc = read_calibration(cfg["calibration"], notes)      # validated before any output exists
    cfg = _channel_of(cfg, doc, notes)
    apriori = doc["sensor_apriori"]
    names = corrected_names(cfg["strips"], cfg)    # two inputs onto one output: refused before any work
    # the strips were georeferenced with the calibration's a priori model unless told otherwise
    with OutputStaging(cfg["out"], inputs=input_files(cfg), overwrite=cfg["overwrite"]) as st:
        prestart_correction(cfg, len(names))     # one name per file
        inputs = load_headers(cfg, progress.sub(0.0, 0.2))
        inputs.sensor = sensor_from_json(apriori)
        st.refuse_existing([os.path.join("corrected", names[p])
                            for p in dict.fromkeys(s.path for s in inputs.strips)])   # before the work
        reports = []
        paths = correct_all(cfg, inputs, doc["sensor_estimated"], st, progress.sub(0.2, 1.0), reports=reports)
    final = [st.final(os.path.relpath(p, st.staging)) for p in paths]
    warnings = list(inputs.warnings)
    for r in reports:
        warnings += correction_warnings(r, cfg)
    return {"command": NAME, "out": st.out_dir, "outputs": {"corrected": final}, "warnings": warnings,
            "notes": notes + list(st.notes),
            "files": [{k: r[k] for k in ("name", "n_points", "n_changed", "n_outside", "offset_changed", "offsets",
                                         "method", "kernel")}
                      for r in reports]}


def _channel_of(cfg, doc, notes):
    """The set-up with the scanner channel the calibration was made for (calibrate's
    scanner_channel): its points are the ones corrected; another channel asked for is refused."""
    made_for = (doc.get("config") or {}).get("scanner_channel")
    if made_for is None:
        return cfg
    if cfg["scanner_channel"] is None:
        notes.append(f"{cfg['calibration']} is the calibration of scanner channel {made_for}: only that channel's "
                     "points are corrected")
        return dict(cfg, scanner_channel=made_for)
    if cfg["scanner_channel"] != made_for:
        from ...core.errors import ConfigError

        raise ConfigError("scanner_channel", f"{cfg['scanner_channel']} asked for, but {cfg['calibration']} is the "
                          f"calibration of scanner channel {made_for}: give that channel's calibration, or "
                          f"--scanner-channel {made_for}")
    return cfg


def load_headers(cfg, progress):
    """The load stage without reading points (apply streams them once, chunk by chunk): the
    strips' header checks, CRS and trajectory; one header-only Strip per file (no times: each
    file's time system is decided from its first and last points by correct_all)."""
    import numpy as np

    from ...core.io import las as lasio
    from ...core.io.pointcloud import Strip
    from ...core.io.trajectory import read_trajectory
    from ..inputs import Inputs, file_warnings, strips_crs

    progress.update(0.0, "reading the strips' headers")
    paths, crs_wkt, infos = lasio._checked(cfg["strips"], cfg["crs"], cfg["scanner_channel"])
    empty = np.empty(0)
    strips = [Strip(name=name, path=info.path, x=empty, y=empty, z=empty, gps_time=empty,
                    index=np.empty(0, np.int64), info=info, crs_wkt=crs_wkt or info.crs_wkt)
              for info, name in zip(infos, lasio.unique_names(paths))]
    crs = strips_crs(strips, cfg)
    progress.update(0.5, "reading the trajectory")
    traj = read_trajectory(cfg["trajectory"], fmt=cfg["trajectory_format"], strip_crs=crs,
                           **(cfg["trajectory_ascii"] or {}))
    progress.update(1.0, f"read {len(strips)} strip headers")
    return Inputs(strips=strips, trajectory=traj, crs=crs, sensor=None,
                  warnings=list(crs.warnings) + file_warnings(strips))


def summary(result):
    lines = ["corrected:"] + ["  " + p for p in result["outputs"]["corrected"]]
    return "\n".join(lines + [f"warning: {w}" for w in result.get("warnings", [])])
