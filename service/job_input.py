"""A job's input as :func:`egomotion.data.inputs.open_input` opens it: one description the server, the job
process and every Ray actor open alike (a KITTI root with its sequence, a ROS bag, a EuRoC folder, a stereo folder
with its calibration file in it: any input that needs no further flags)."""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

from egomotion.data.inputs import input_kind, open_input
from egomotion.data.sequence import StereoSequence


@dataclass(frozen=True)
class JobInput:
    """``path`` and ``sequence`` (a KITTI root's sequence; None for any other input) opened with every file
    confined to ``confine_to`` and frames bounded by ``max_pixels``; plain values, so that it travels to a Ray
    actor as :meth:`as_dict`."""

    path: str
    sequence: str | None
    confine_to: str | None = None
    max_pixels: int | None = None

    @classmethod
    def of_job(cls, data_path: str | Path, sequence: str | None, confine_to: str | Path | None,
               max_pixels: int | None) -> "JobInput":
        """A job's input: its record's ``sequence`` names the KITTI sequence for a KITTI root only (for any other
        input it is the input's own name, which ``open_input`` does not take)."""
        kitti = input_kind(data_path) == "kitti"
        return cls(str(data_path), sequence if kitti else None, None if confine_to is None else str(confine_to),
                   max_pixels)

    def open(self, ground_truth: bool = True) -> StereoSequence:
        """The input's sequence, an unreadable frame bridged over as ``egomotion run`` does (reported in
        ``motion.csv``, not the job's end)."""
        sequence = open_input(self.path, self.sequence, ground_truth=ground_truth, confine_to=self.confine_to,
                              max_pixels=self.max_pixels)
        sequence.skip_unreadable = True
        return sequence

    def as_dict(self) -> dict:
        return asdict(self)


def input_warnings(sequence: StereoSequence) -> list[str]:
    """What ``egomotion run`` warns of about an input: frames its reader left out (unpaired left/right frames) and
    rectified rows that do not line up (``egomotion.data.row_check``: a bad calibration must not pass silently)."""
    from egomotion.data.row_check import check_rows

    warnings = list(sequence.meta.get("warnings", []))
    check = check_rows(sequence)
    if check is not None and check.warning():
        warnings.append(check.warning())
    return warnings
