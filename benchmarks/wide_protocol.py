"""The wide protocol: every accuracy decision judged on many exact conditions instead of a few clips.

Each shared stereo clip is played at frame steps 1, 2 and 3, mirrored and not, forwards and backwards
(``egomotion.data.conditions``), and the synthetic turn and follow scenes (``egomotion.data.synthetic``, rendered
at the processing size, or at KITTI's 1241x376 for ``native``) likewise: 12 conditions a clip. Every condition is
written once in the KITTI layout under a work folder, so ours, the OpenCV peer and ORB-SLAM3 read the very same
frames, calibration and ground truth. The figures: t_rel of each condition (devkit segments of 10-50 m starting
every 10 frames of the drive), all segments of all conditions pooled in one mean, and the worst condition.
"""
from __future__ import annotations

import argparse
import os
import shutil
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Mapping, Sequence

from egomotion.data.conditions import Condition, apply_condition, wide_conditions
from egomotion.evaluation.odometry import DEFAULT_STEP, OdometryMetrics, PooledOdometry, pool_sequences

from .common import StereoClip

SYNTHETIC_SCENES = ("turn", "follow")
SYNTHETIC_FRAMES = 31  # ~30 m of street a scene, ~1 m a frame
NATIVE_RENDER = (1241, 376)  # KITTI's grey camera, as the synthetic module's KITTI_LIKE
MAX_WORSE = 1.05  # a setting is kept only if no condition gets more than 5 % worse (and the pool improves)


@dataclass(frozen=True)
class WideCondition:
    """One condition of the protocol: a source clip played under ``condition``, written as ``clip``."""

    source: str  # the source's short name: a KITTI sequence ("00") or a synthetic scene ("synthetic turn")
    condition: Condition
    clip: StereoClip  # the condition in the KITTI layout (its frame_step: the condition's)

    @property
    def label(self) -> str:
        return f"{self.source} {self.condition.label}"


def parse_steps(text: str) -> tuple[int, ...]:
    """``"1,2,3"`` -> (1, 2, 3); ``ValueError`` naming the text for anything but positive integers."""
    try:
        steps = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise ValueError(f"frame steps must be comma-separated integers >= 1, got {text!r}") from None
    if not steps or min(steps) < 1:
        raise ValueError(f"frame steps must be comma-separated integers >= 1, got {text!r}")
    return steps


def choose_conditions(frame_steps: Sequence[int], mirror: str = "both", direction: str = "both") -> list[Condition]:
    """The protocol's conditions, or a subset: ``mirror`` both/plain/mirrored, ``direction`` both/forwards/backwards."""
    mirrors = {"both": (False, True), "plain": (False,), "mirrored": (True,)}
    directions = {"both": (False, True), "forwards": (False,), "backwards": (True,)}
    if mirror not in mirrors or direction not in directions:
        raise ValueError(f"mirror must be one of {sorted(mirrors)} and direction one of {sorted(directions)}, "
                         f"got {mirror!r}, {direction!r}")
    return wide_conditions(tuple(frame_steps), mirrors[mirror], directions[direction])


def render_size(size: str) -> tuple[int, int]:
    """The size the synthetic scenes are rendered at for a processing size (its own, or KITTI's for native)."""
    if size == "native":
        return NATIVE_RENDER
    width, height = (int(v) for v in size.lower().split("x"))
    return width, height


def synthetic_cache() -> Path:
    """Where rendered scenes are kept between runs: ``$XDG_CACHE_HOME/hybrid-egomotion/synthetic``."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "hybrid-egomotion" / "synthetic"


def synthetic_clip(scene: str, size: tuple[int, int], frames: int = SYNTHETIC_FRAMES, seed: int = 0,
                   cache: Path | None = None) -> StereoClip:
    """The synthetic ``scene`` (turn or follow) rendered at ``size`` as a KITTI-layout clip with its exact
    calibration and ground truth; rendered once and kept in ``cache`` (default :func:`synthetic_cache`)."""
    from egomotion.data.kitti_writer import write_kitti_sequence
    from egomotion.data.synthetic import make_following_scene, make_turning_scene, render_sequence

    makers = {"turn": make_turning_scene, "follow": make_following_scene}
    if scene not in makers:
        raise ValueError(f"synthetic scene must be one of {', '.join(makers)}, got {scene!r}")
    name = f"synthetic_{scene}_s{seed}_n{frames}_{size[0]}x{size[1]}"
    root = (cache or synthetic_cache()) / name
    if not (root / "poses" / "00.txt").is_file():
        rendered = render_sequence(frames, size[0], size[1], seed=seed, scene=makers[scene](seed))
        root.parent.mkdir(parents=True, exist_ok=True)
        partial = Path(tempfile.mkdtemp(prefix=f".{name}-", dir=root.parent))
        write_kitti_sequence(partial, "00", ((f.left, f.right) for f in rendered), rendered[0].camera,
                             [f.pose_world for f in rendered], [0.1 * f.index for f in rendered])
        shutil.rmtree(root, ignore_errors=True)
        partial.rename(root)  # whole or not at all: a killed run leaves no half-rendered scene behind
    return StereoClip(name, root, "00")


def materialise(sources: Sequence[tuple[str, StereoClip]], conditions: Sequence[Condition], workdir: Path,
                max_frames: int | None = None) -> list[WideCondition]:
    """Every condition of every source clip written under ``workdir`` (the caller removes it). A mirrored clip is
    written once and its steps and reversals link to its images."""
    from egomotion.data.kitti import open_kitti_sequence

    out = []
    for n, (source, clip) in enumerate(sources):
        sequence = open_kitti_sequence(clip.root, clip.sequence).truncated(max_frames)
        bases = {False: sequence}
        if any(c.mirrored for c in conditions):
            bases[True] = apply_condition(sequence, Condition(mirrored=True), workdir / f"{n}-mirrored")
        for condition in conditions:
            played = replace(condition, mirrored=False)
            slug = f"{n}-k{condition.frame_step}{'-m' * condition.mirrored}{'-r' * condition.reversed}"
            if condition.mirrored and played == Condition():
                root = bases[True].root
            else:  # unmirrored images are linked, not copied
                root = apply_condition(bases[condition.mirrored], played, workdir / slug).root
            out.append(WideCondition(source, condition, StereoClip(f"{clip.name} {condition.label}", Path(root),
                                                                   clip.sequence, condition.frame_step)))
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The protocol's options, as ``benchmarks.odometry`` and ``benchmarks.sweep`` both take them."""
    wide = parser.add_argument_group("--protocol wide", "the conditions made from each clip (docs/benchmarks.md)")
    wide.add_argument("--protocol", choices=("clips", "wide"), default="clips",
                      help="clips: each clip as it is; wide: each clip at several frame steps, mirrored and not, "
                           "forwards and backwards, plus the synthetic scenes; pooled and worst condition")
    wide.add_argument("--frame-steps", default="1,2,3", help="the conditions' frame steps (comma-separated)")
    wide.add_argument("--mirror", choices=("both", "plain", "mirrored"), default="both",
                      help="the clips as recorded, mirrored (left-right, cameras swapped), or both")
    wide.add_argument("--direction", choices=("both", "forwards", "backwards"), default="both",
                      help="the clips played forwards, backwards (a car reversing), or both")
    wide.add_argument("--synthetic", default=",".join(SYNTHETIC_SCENES),
                      help="synthetic scenes added to the clips (comma-separated turn,follow; '' for none)")
    wide.add_argument("--synthetic-frames", type=int, default=SYNTHETIC_FRAMES, help="frames rendered a scene")
    wide.add_argument("--synthetic-seeds", default="0",
                      help="the streets each synthetic scene is rendered as (scene seeds, comma-separated): one "
                           "street is one sample of its kind of drive, as one clip is")


def protocol_from_arguments(args: argparse.Namespace) -> tuple[list[Condition], list[str], list[int]]:
    """(conditions, synthetic scenes, their streets' seeds) from :func:`add_arguments`' options; ``ValueError``
    naming a bad one, before any condition is written."""
    conditions = choose_conditions(parse_steps(args.frame_steps), args.mirror, args.direction)
    seeds = scene_seeds(args.synthetic_seeds)
    scenes = [s.strip() for s in args.synthetic.split(",") if s.strip()]
    unknown = sorted(set(scenes) - set(SYNTHETIC_SCENES))
    if unknown:
        raise ValueError(f"unknown synthetic scenes {unknown}; choose from {', '.join(SYNTHETIC_SCENES)}")
    return conditions, scenes, seeds


def scene_seeds(text: str) -> list[int]:
    """The ``--synthetic-seeds`` list: distinct integers >= 0; ``ValueError`` naming a bad entry."""
    seeds = []
    for part in (p.strip() for p in text.split(",")):
        if not part.isdigit():
            raise ValueError(f"--synthetic-seeds takes integers >= 0, comma-separated; got {part!r} in {text!r}")
        if int(part) not in seeds:
            seeds.append(int(part))
    return seeds


def synthetic_source(scene: str, seed: int) -> str:
    """A synthetic street's source label: ``synthetic follow`` for seed 0 (the protocol's default street),
    ``synthetic follow s2`` for another."""
    return f"synthetic {scene}" + (f" s{seed}" if seed else "")


def conditions_at(size: str, clips: Sequence[StereoClip], scenes: Sequence[str], conditions: Sequence[Condition],
                  workdir: Path, max_frames: int | None = None, synthetic_frames: int = SYNTHETIC_FRAMES,
                  synthetic_seeds: Sequence[int] = (0,)) -> list[WideCondition]:
    """Every condition of the clips and of the synthetic scenes (each rendered for ``size`` as the street of
    every seed in ``synthetic_seeds``), written under ``workdir``."""
    sources = [(clip.sequence, clip) for clip in clips]
    sources += [(synthetic_source(scene, seed), synthetic_clip(scene, render_size(size), synthetic_frames, seed))
                for scene in scenes for seed in synthetic_seeds]
    return materialise(sources, conditions, workdir / size.replace("x", "_"), max_frames)


def pool_conditions(per_condition: Mapping[str, OdometryMetrics]) -> PooledOdometry:
    """All segments of all conditions in one mean. Their segments start every 10 frames of the drive whatever the
    frame step (``segment_step``), so the differing steps in pairs are labelled alike for pooling."""
    return pool_sequences({name: replace(m, step=DEFAULT_STEP) for name, m in per_condition.items()})


def worst_condition(per_condition: Mapping[str, float | None]) -> tuple[str, float] | None:
    """(label, t_rel) of the condition with the largest t_rel; None when no condition has a figure."""
    scored = [(name, value) for name, value in per_condition.items() if value is not None]
    return max(scored, key=lambda item: item[1]) if scored else None


def worst_change(candidate: Mapping[str, float | None], baseline: Mapping[str, float | None]
                 ) -> tuple[str, float] | None:
    """(label, candidate / baseline t_rel) of the condition that got most worse against ``baseline``."""
    ratios = {name: value / baseline[name] for name, value in candidate.items()
              if value is not None and baseline.get(name)}
    return max(ratios.items(), key=lambda item: item[1]) if ratios else None


@dataclass(frozen=True)
class SeededChange:
    """One condition's t_rel over several RANSAC seeds, a candidate's against the baseline's."""

    ratio: float  # mean over the candidate's seeds / mean over the baseline's
    difference: float  # the two means' difference, t_rel %
    standard_error: float  # that difference's standard error (Welch: each side's seed variance over its count)

    @property
    def clearly_worse(self) -> bool:
        """More than 5 % worse, and by more than twice the seeds' standard error of the difference: a condition
        whose figure a change of seed alone moves by more than 5 % is judged against that noise, not the 5 %."""
        return self.ratio > MAX_WORSE and self.difference > 2.0 * self.standard_error


def seeded_changes(candidate: Mapping[str, Sequence[float | None]], baseline: Mapping[str, Sequence[float | None]]
                   ) -> dict[str, SeededChange]:
    """Each condition's :class:`SeededChange`, from its t_rel under each seed (conditions without a figure under
    some seed, or none under the baseline, are left out; a single seed has no spread, standard error 0)."""
    import statistics

    changes = {}
    for name, values in candidate.items():
        base = baseline.get(name)
        if not base or any(v is None for v in values) or any(v is None for v in base) or not values:
            continue
        mean_c, mean_b = statistics.fmean(values), statistics.fmean(base)
        if mean_b <= 0:
            continue
        variance = sum(statistics.variance(v) / len(v) for v in (values, base) if len(v) > 1)
        changes[name] = SeededChange(mean_c / mean_b, mean_c - mean_b, variance ** 0.5)
    return changes


def keeps(candidate_pooled: float | None, baseline_pooled: float | None, change: tuple[str, float] | None) -> bool:
    """The protocol's rule: the pooled t_rel improves and no condition gets more than 5 % worse."""
    if candidate_pooled is None or baseline_pooled is None or change is None:
        return False
    return candidate_pooled < baseline_pooled and change[1] <= MAX_WORSE
