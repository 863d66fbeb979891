"""Dataset statistics (paper Table 2, the per-subject sequence tables and the sequence-length
distribution)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class SequenceInfo:
    subject: str
    sequence: str
    location: str
    activity: str
    n_frames: int
    fps: float
    gender: str

    @property
    def seconds(self) -> float:
        return self.n_frames / self.fps


def _shares(infos: list[SequenceInfo], key: str) -> dict[str, dict[str, float]]:
    total = sum(i.n_frames for i in infos)
    out: dict[str, dict[str, float]] = {}
    for i in infos:
        out.setdefault(getattr(i, key), {"frames": 0, "sequences": 0})
        out[getattr(i, key)]["frames"] += i.n_frames
        out[getattr(i, key)]["sequences"] += 1
    for v in out.values():
        v["percent_frames"] = 100.0 * v["frames"] / max(total, 1)
    return dict(sorted(out.items()))


def release_statistics(infos: list[SequenceInfo]) -> dict:
    """Totals, frames per location and gender (with shares) and sequence-length quartiles [s]."""
    seconds = np.array([i.seconds for i in infos])
    q = np.percentile(seconds, [0, 25, 50, 75, 100]) if len(seconds) else np.full(5, np.nan)
    return {"subjects": len({i.subject for i in infos}), "sequences": len(infos),
            "frames": int(sum(i.n_frames for i in infos)), "minutes": float(seconds.sum() / 60),
            "per_location": _shares(infos, "location"), "per_gender": _shares(infos, "gender"),
            "length_s": dict(zip(("min", "q1", "median", "q3", "max"), map(float, q)))}


def statistics_markdown(infos: list[SequenceInfo], stats: dict) -> str:
    """Table 2's counts, the shares and the per-subject sequence table as Markdown."""
    lines = ["### Dataset overview (paper Table 2: EMDB 10 subjects, 81 sequences, 58.3 min)", "",
             "| subjects | sequences | frames | minutes |", "|---|---|---|---|",
             f"| {stats['subjects']} | {stats['sequences']} | {stats['frames']} | {stats['minutes']:.2f} |", ""]
    for key, title in (("per_location", "location (paper: MVS 15.5 %, indoor 12.7 %, outdoor 71.8 %)"),
                       ("per_gender", "gender (paper: female 55.4 %, male 44.6 % of frames)")):
        lines += [f"| {title} | sequences | frames | % of frames |", "|---|---|---|---|"]
        lines += [
            f"| {k} | {v['sequences']} | {v['frames']} | {v['percent_frames']:.1f} |" for k, v in stats[key].items()
        ]
        lines.append("")
    L = stats["length_s"]
    lines += ["| length [s] | min | 1st quartile | median | 3rd quartile | max |", "|---|---|---|---|---|---|",
              f"| | {L['min']:.1f} | {L['q1']:.1f} | {L['median']:.1f} | {L['q3']:.1f} | {L['max']:.1f} |", "",
              "| subject | sequence | location | activity | frames |", "|---|---|---|---|---|"]
    lines += [f"| {i.subject} | {i.sequence} | {i.location} | {i.activity} | {i.n_frames} |" for i in infos]
    return "\n".join(lines) + "\n"
