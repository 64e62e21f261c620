"""The as-built model file a test-stand engineer would transcribe from the rig's build sheet.

:func:`model_sections` reads nothing but the build sheet (``rig.json``, :func:`.campaign.
rig_sheet`): the controller's implementation, the sensors' datasheets and the nominal design
values. It never sees a campaign's drawn parameters, its hidden effect or its sensor offsets
(those are the labels'), so two campaigns of different seeds get the same file. The result is
the suite's one parameters-file format (``tvc_common.params_file``, sections ``tvc_plant_sim``
and ``tvc_controller``), written beside ``rig.json`` as ``rig.yaml`` and loaded by
``tvc-diagnose --params`` like any other model.

What the transcription decides (the sheet in this rig's words -> the suite's fields):

- the loop rate is the control ``period`` (1 / ``loop_rate``); the analog current loop is
  ``current_loop: analog``, its sheet rate is ``current_loop_rate``; the Euler integrators,
  derivative filter and the discretisations keep their names;
- the detached pendulum's pivot damping is ``b2_detached``; the spring's structural damping
  and the brace are ``spring_damping``, ``brace_stiffness``, ``brace_damping``;
- the pendulum hangs under gravity: ``gravity_spring: true`` with the rate from eq. (12)
  (``gravity_spring_rate: 0``, from the sheet's ``m_p``, ``d_cg``, ``d1``);
- each channel's datasheet noise and converter step: ``*_noise`` and ``*_resolution``; the
  resolver's jitter in steps times its step (``screw_lead / 2**resolver_bits``) is
  ``resolver_noise`` in metres; offsets are nominally zero (the sheet gives only the bound of
  the logged current channel's offset, which is on that channel alone:
  ``current_offset_in_loop: false``);
- the limits the sheet says are not built (``None``): the plant's amplifier ``voltage_limit``
  and ``hard_stop`` null (none), the suite controller's command ``rate_limit``,
  ``stroke_limit`` and PI ``voltage_limit`` at the top of their allowed ranges (the suite's
  controller always clamps; these clamps are never reached on this rig).

What the file cannot say: the resolver converter's velocity filter (``velocity_cutoff``, the
suite's resolver velocity is unfiltered), the logger's rates and jitter (the recordings carry
their own stamps), and the integration (RK4 at ten sub-steps per period; a simulator's
choice, not the rig's).
"""

from __future__ import annotations

from typing import Any, Dict, Mapping

from tvc_common.params_file import CONTROLLER_SECTION, PLANT_SECTION, write_params_file

__all__ = ["MODEL_FILE", "NOMINAL_FIELDS", "CHANNEL_FIELDS", "SUITE_NO_LIMIT", "model_sections",
           "write_model_file"]

#: File name of the model file beside ``rig.json``.
MODEL_FILE = "rig.yaml"

#: The sheet's nominal values -> the suite's plant fields.
NOMINAL_FIELDS = {"m1": "m1", "m2": "m2", "b1": "b1", "b2": "b2", "b2_pivot": "b2_detached",
                  "k": "spring_rate", "spring_damping": "spring_damping", "d1": "d1",
                  "d2": "d2", "m_p": "m_p", "d_cg": "d_cg", "brace_stiffness": "brace_stiffness",
                  "brace_damping": "brace_damping", "R": "R", "L": "L", "k_t": "k_t",
                  "k_b": "k_b", "N": "N"}

#: The sheet's analog channels -> the suite's (noise, resolution) fields.
CHANNEL_FIELDS = {"current": ("current_noise", "current_resolution"),
                  "load": ("load_noise", "load_resolution"),
                  "pot": ("position_noise", "position_resolution"),
                  "hammer": ("hammer_noise", "hammer_resolution"),
                  "voltage": ("voltage_noise", "voltage_resolution")}

#: The suite controller's clamps where the sheet has none: the top of each allowed range
#: (``tvc_controller.parameters.PARAMETER_RANGES``; not imported: this package stays apart).
SUITE_NO_LIMIT = {"rate_limit": 10.0, "stroke_limit": 1.0, "voltage_limit": 1000.0}

_SHEET_LIMITS = {"command_rate_m_per_s": "rate_limit", "command_stroke_m": "stroke_limit",
                 "controller_voltage_V": "voltage_limit"}


def model_sections(sheet: Mapping[str, Any]) -> Dict[str, Dict[str, Any]]:
    """``{section: {field: value}}`` of the as-built model, from the build sheet alone.

    Parameters
    ----------
    sheet : mapping
        The build sheet as written to ``rig.json`` (:func:`.campaign.rig_sheet`).
    """
    nominal, sensors = sheet["nominal"], sheet["sensors"]
    build, gains = sheet["controller"]["build"], sheet["controller"]["gains"]
    limits = sheet["limits"]
    plant: Dict[str, Any] = {"rig": "pendulum", "attachment": "attached"}
    plant.update({suite: float(nominal[name]) for name, suite in NOMINAL_FIELDS.items()})
    plant.update({"gravity_spring": True, "gravity_spring_rate": 0.0,
                  "voltage_limit": limits["motor_voltage_V"],
                  "hard_stop": limits["hard_stop_m"]})
    bits = int(sensors["resolver_bits"])
    lsb = float(sensors["screw_lead"]) / (1 << bits) if bits else 0.0
    plant.update({"resolver_bits": bits, "screw_lead": float(sensors["screw_lead"]),
                  "resolver_noise": float(sensors["resolver_noise_lsb"]) * lsb,
                  "resolver_offset": 0.0})
    for channel, (noise, resolution) in CHANNEL_FIELDS.items():
        plant[noise] = float(sensors[channel]["noise"])
        plant[resolution] = float(sensors[channel]["lsb"])
    plant.update({"current_offset": 0.0, "current_offset_in_loop": False, "force_offset": 0.0,
                  "position_offset": 0.0, "voltage_offset": 0.0, "hammer_offset": 0.0})
    ctrl: Dict[str, Any] = {name: float(v) for name, v in gains.items()}
    ctrl.update({
        "period": 1.0 / float(build["loop_rate"]),
        "current_loop": build["current_loop"],
        "current_loop_rate": float(build["current_loop_rate"]),
        "integrator": build["integrator"],
        "derivative_on": build["derivative_on"],
        "derivative_filter_hz": (0.0 if build["derivative_filter"] is None
                                 else float(build["derivative_filter"])),
        "derivative_discretisation": build["derivative_discretisation"],
        "dff_discretisation": build["dff_discretisation"],
        "dff_form": "highpass",
        "position_feedback": "actuator",
        "current_limit": float(build["current_limit"]),
        "integrator_rail": float(build["integrator_rail"]),
    })
    for key, field in _SHEET_LIMITS.items():
        value = limits[key]
        ctrl[field] = SUITE_NO_LIMIT[field] if value is None else float(value)
    return {PLANT_SECTION: plant, CONTROLLER_SECTION: ctrl}


def write_model_file(path: str, sheet: Mapping[str, Any]) -> None:
    """Write :func:`model_sections` of ``sheet`` as a ROS 2 parameters YAML, atomically."""
    write_params_file(path, model_sections(sheet), header=(
        "As-built model of bench.reference_rig, transcribed from its build sheet (rig.json):\n"
        "nominal design values and datasheets only, never a campaign's drawn values or hidden\n"
        "effect. Use: tvc-diagnose --params this file. null = none (no limit)."))
