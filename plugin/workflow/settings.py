"""The validated set-up turned into core objects: the a priori sensor, parameter modes, sigmas."""

import numpy as np

from ..core.geo.sensor import SensorModel


# --- configuration -> core objects -------------------------------------------------
def sensor_from_config(cfg):
    """The a priori sensor model (core units)."""
    return SensorModel.from_degrees(
        lever_arm=cfg["lever_arm"],
        mounting_deg=cfg["mounting_deg"],
        boresight_deg=cfg["boresight_deg"],
        range_bias=cfg["range_bias_m"],
        range_scale=cfg["range_scale"],
        scan_angle_bias_deg=cfg["scan_angle_bias_deg"],
    )


#: config parameter name -> (unit conversion factor user->core)
_USER_UNIT = {
    "boresight_roll": np.pi / 180, "boresight_pitch": np.pi / 180, "boresight_heading": np.pi / 180,
    "scan_angle_bias": np.pi / 180, "range_bias": 1.0, "lever_x": 1.0, "lever_y": 1.0, "lever_z": 1.0,
    "range_scale": 1.0,
}


def param_specs(cfg):
    """config['estimate'] -> {name: adjustment.ParamSpec} in core units; a mode equal to the
    default set-up's is marked by_default (the reasons say "fixed by default", not "by the user")."""
    from ..core.adjustment.problem import ParamSpec
    from ..core.config import DEFAULT_ESTIMATE

    out = {}
    for name, mode in cfg["estimate"].items():
        f = _USER_UNIT[name]
        if isinstance(mode, dict):
            value = None if mode.get("prior") is None else mode["prior"] * f
            out[name] = ParamSpec(mode="prior", value=value, sigma=mode["sigma"] * f)
        else:
            out[name] = ParamSpec(mode=mode, by_default=mode == DEFAULT_ESTIMATE[name])
    return out


def trajectory_model(cfg, accuracy=None):
    """The adjustment's TrajectoryModel from the set-up (strip_offsets, strip_offsets_free,
    trajectory_model); accuracy: the trajectory's own per-epoch sigmas (io.trajectory.TrajectoryAccuracy)."""
    from ..core.adjustment.problem import TrajectoryModel

    tm = cfg["trajectory_model"]
    return TrajectoryModel(components=cfg["strip_offsets"], knot_spacing_s=tm["knot_spacing_s"],
                           free=cfg["strip_offsets_free"], drift_time_s=tm["drift_time_s"],
                           wander_time_s=tm["wander_time_s"], accuracy=accuracy,
                           position_offset_share=tm["position_offset_share"],
                           attitude_offset_share=tm["attitude_offset_share"],
                           min_planes_per_interval=tm["min_planes_per_interval"], max_parameters=tm["max_parameters"],
                           attitude_frame=tm["attitude_frame"])


def sigmas_from_config(cfg):
    s = cfg["sigmas"]
    d2r = np.pi / 180
    return {
        "position_h": s["position_m"],
        "position_v": s["position_vertical_m"] if s["position_vertical_m"] is not None else s["position_m"],
        "roll_pitch": s["attitude_deg"] * d2r,
        "heading": (s["heading_deg"] if s["heading_deg"] is not None else s["attitude_deg"]) * d2r,
        "range": s["range_m"],
        "scan_angle": s["scan_angle_deg"] * d2r,
        "position_noise": s["position_noise_m"],
        "attitude_noise": s["attitude_noise_deg"] * d2r,
        "position_wander": s["position_wander_m"],
        "attitude_wander": s["attitude_wander_deg"] * d2r,
        "plane_strip": s["plane_strip_m"],
    }


# --- planes ------------------------------------------------------------------------
def plane_params(cfg):
    from ..core.planes.model import PlaneParams

    return PlaneParams.from_config(cfg["planes"])
