"""The raw capture's layout: the names of its folders and files, and the EMDB naming rule (one for
the raw capture, the simulator, the partition keys and the release). The simulator writes this
layout, the readers and the assets read it::

    <raw>/rig/apriltag_recording/       cameras.json, meta.json, em.parquet, arkit_poses.json, views
    <raw>/P{k}/subject.json             the subject's gender and body facts
    <raw>/P{k}/studio/                  cameras.json, scan.ply, scan_keypoints/<camera>/
    <raw>/P{k}/calibration/             the 3 s skin-to-sensor calibration (cameras.json, em.parquet, ...)
    <raw>/P{k}/phone_tag/               the phone's Apriltag seen by the studio (phone pose accuracy)
    <raw>/P{k}/{NN}_{name}/             phone.r3d, audio.wav, em.parquet, meta.json, keypoints/, masks/

Naming rule:

- Subject folders: ``P{k}`` (``P0`` … ``P9`` in EMDB; more digits allowed).
- Sequence folders: ``{NN}_{name}``, two digits first (``09_outdoor_walk``). The public tools
  rely on it: EMDB's ``visualize.py`` takes ``int()`` of the part before the first ``_``, WHAM and
  GVHMR split the folder name as ``name[:2]`` / ``name[3:]``.
- Sequence partition keys and release names: ``{subject}_{sequence}`` (``P0_09_outdoor_walk``);
  the release pickle is ``{subject}_{sequence}_data.pkl`` in the sequence folder.

Every part is ASCII letters, digits, ``_`` or ``-``, so a name is a valid Dagster partition key
and cannot name a folder outside the root it is joined to.
"""

from __future__ import annotations

import re

# the rig level
RIG_DIR = "rig"
APRILTAG_RECORDING_DIR = "apriltag_recording"
ARKIT_POSES_JSON = "arkit_poses.json"
# a subject's folder
SUBJECT_JSON = "subject.json"
STUDIO_DIR = "studio"
CALIBRATION_DIR = "calibration"
PHONE_TAG_DIR = "phone_tag"
SCAN_PLY = "scan.ply"
SCAN_KEYPOINTS_DIR = "scan_keypoints"
# a recording's folder (sequence, calibration, rig)
CAMERAS_JSON = "cameras.json"
IMAGES_DIR = "images"  # the studio cameras' frames of a recording
META_JSON = "meta.json"
EM_LOG = "em.parquet"
PHONE_R3D = "phone.r3d"
AUDIO_WAV = "audio.wav"
KEYPOINTS_DIR = "keypoints"
MASKS_DIR = "masks"


def mask_name(frame: int) -> str:
    """The person-mask file of video frame ``frame`` in a sequence's ``masks/``."""
    return f"{frame:05d}.png"


SUBJECT_PATTERN = re.compile(r"P[0-9]{1,3}")
SEQUENCE_PATTERN = re.compile(r"[0-9]{2}_[A-Za-z0-9][A-Za-z0-9_-]{0,124}")


class NamingError(ValueError):
    """A subject, sequence folder or sequence key outside the naming rule."""


def check_subject(subject: str) -> str:
    """``subject`` if it is a valid subject folder name (``P{k}``), else raise :class:`NamingError`."""
    if not isinstance(subject, str) or not SUBJECT_PATTERN.fullmatch(subject):
        raise NamingError(f"subject key {subject!r} must match {SUBJECT_PATTERN.pattern} (P0, P1, …)")
    return subject


def check_sequence(sequence: str) -> str:
    """``sequence`` if it is a valid sequence folder name (``{NN}_{name}``), else raise."""
    if not isinstance(sequence, str) or not SEQUENCE_PATTERN.fullmatch(sequence):
        raise NamingError(f"sequence folder {sequence!r} must match {SEQUENCE_PATTERN.pattern} "
                         "(two digits, '_', a name: 09_outdoor_walk)")
    return sequence


def sequence_folder(index: int, name: str) -> str:
    """The folder name of the ``index``-th sequence (0–99) called ``name``: ``{index:02d}_{name}``."""
    if not 0 <= index <= 99:
        raise NamingError(f"sequence index {index} is outside 0–99 (two digits)")
    return check_sequence(f"{index:02d}_{name}")


def sequence_key(subject: str, sequence: str) -> str:
    """The sequence's partition key and release name ``{subject}_{sequence}``."""
    return f"{check_subject(subject)}_{check_sequence(sequence)}"


def split_sequence_key(key: str) -> tuple[str, str]:
    """(subject, sequence folder) of a sequence key ``{subject}_{sequence}``."""
    subject, _, sequence = key.partition("_") if isinstance(key, str) else ("", "", "")
    if not subject or not sequence:
        raise NamingError(f"sequence partition key {key!r} is not '<subject>_<sequence>'")
    sequence_key(subject, sequence)
    return subject, sequence
