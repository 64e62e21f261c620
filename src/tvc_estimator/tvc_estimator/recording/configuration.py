"""The rig configuration a recording was made in, read from the recording itself.

Every tool that analyses or re-simulates a recording needs to know how the rig was set up
for it: the structure (``pendulum`` or ``rigid``), how the actuator met the pendulum
(``attached``, ``detached``, ``braced``) and whether dynamic force feedback was on. That is
in the recording's description (``/tvc/description``, or the ``.npz``'s): the experiment's
plant overrides ``rig`` (a mapping, or the word ``"rigid"`` for an imported rigid-axis
recording), an in-process run's full ``plant`` and ``controller`` sections, and the
profile's ``dff`` switch (or the description's own ``dff``, as the reference rig writes
it). :func:`recording_configuration` reads them, in that order of precedence (the run's own
overrides first), and says in one line which configuration it used and whether the
recording stated each part, so that a tool never silently assumes one.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Optional

from tvc_plant_sim.parameters import ATTACHMENTS, RIGS

__all__ = ["RecordingConfiguration", "recording_configuration", "configuration_line"]


@dataclass(frozen=True)
class RecordingConfiguration:
    """How the rig was set up for one recording.

    Attributes
    ----------
    rig : str
        ``pendulum`` or ``rigid`` (:data:`tvc_plant_sim.parameters.RIGS`).
    attachment : str
        ``attached``, ``detached`` or ``braced``.
    dff : bool
        Dynamic force feedback on.
    stated : tuple of str
        Which of ``rig``, ``attachment``, ``dff`` the recording states (the others are the
        defaults: pendulum, attached, DFF off).
    """

    rig: str
    attachment: str
    dff: bool
    stated: tuple

    def overrides(self) -> dict:
        """The plant-parameter overrides for this configuration (``rig``, ``attachment``)."""
        return {"rig": self.rig, "attachment": self.attachment}

    def line(self) -> str:
        """One line: the configuration used and whether the recording stated it."""
        def word(name: str, text: str) -> str:
            return text if name in self.stated else f"{text} (not stated: default)"
        parts = [word("rig", f"{self.rig} rig")]
        if self.rig == "pendulum":
            parts.append(word("attachment", self.attachment))
        parts.append(word("dff", f"DFF {'on' if self.dff else 'off'}"))
        return "configuration from the recording: " + ", ".join(parts)


def _mapping(value: Any) -> Mapping[str, Any]:
    return value if isinstance(value, Mapping) else {}


def recording_configuration(description: Optional[Mapping[str, Any]]) -> RecordingConfiguration:
    """The configuration of the recording whose description is ``description``.

    Parameters
    ----------
    description : mapping or None
        The recording's description (:attr:`tvc_common.trace.Trace.description`).

    Returns
    -------
    RecordingConfiguration
        With :meth:`RecordingConfiguration.line` saying which configuration it is.

    Raises
    ------
    ValueError
        One line, for a stated rig or attachment that is not one of the known ones.
    """
    desc = _mapping(description)
    rig_field = desc.get("rig")
    overrides = _mapping(rig_field)
    plant = _mapping(desc.get("plant"))
    controller = _mapping(desc.get("controller"))
    profile = _mapping(desc.get("profile"))
    stated = []
    rig = "pendulum"
    if isinstance(rig_field, str):
        rig = rig_field
        stated.append("rig")
    elif "rig" in overrides or "rig" in plant:
        rig = str(overrides.get("rig", plant.get("rig")))
        stated.append("rig")
    attachment = "attached"
    if "attachment" in overrides or "attachment" in plant:
        attachment = str(overrides.get("attachment", plant.get("attachment")))
        stated.append("attachment")
    dff = False
    if isinstance(profile.get("dff"), bool):
        dff = profile["dff"]
        stated.append("dff")
    elif isinstance(desc.get("dff"), bool):        # a foreign rig's description
        dff = desc["dff"]
        stated.append("dff")
    elif isinstance(controller.get("dff_enabled"), bool):
        dff = controller["dff_enabled"]
        stated.append("dff")
    if rig not in RIGS:
        raise ValueError(f"recording description: rig {rig!r} is not one of {', '.join(RIGS)}")
    if attachment not in ATTACHMENTS:
        raise ValueError(f"recording description: attachment {attachment!r} is not one of "
                         f"{', '.join(ATTACHMENTS)}")
    return RecordingConfiguration(rig, attachment, dff, tuple(stated))


def configuration_line(description: Optional[Mapping[str, Any]]) -> str:
    """:meth:`RecordingConfiguration.line` of ``description``, or the one-line reason it has
    none (never raises: for a tool's per-run output)."""
    try:
        return recording_configuration(description).line()
    except ValueError as exc:
        return f"configuration unknown: {exc}"
