"""Training configuration: everything ``egomotion train`` can set, with the paper's defaults."""
from __future__ import annotations

from dataclasses import dataclass, field

from ..config_dict import DictConfig
from ..losses.unsupervised import LossConfig

PAPER_EPOCHS = 50  # paper: 50 epochs in all ...
PAPER_REFINE_FROM_EPOCH = 8  # ... the first 8 without the refinement losses


@dataclass
class TrainConfig(DictConfig):
    """One training run.

    Length: ``steps`` if given, else ``epochs`` passes over the pairs. Phases: base losses only until
    ``refine_from_step`` (default: ``refine_from_epoch`` epochs, or the same 8/50 fraction of ``steps``),
    then base + refinement losses (unless ``refinement`` is False: the ablation).
    Stages before the paper's (each off by default, each measured in docs/training.md): ``teacher`` adds a masked
    loss towards the classical front end's pseudo-labels (:mod:`egomotion.train.teacher`; no ground truth), weighted
    ``teacher_weight``; ``photometric_from_step`` trains on that loss alone before the paper's base losses start,
    with ``geometric_augment`` zooming, cropping and mirroring those samples with their labels; ``flow_sequences``
    adds left-only sequences (temporal pairs for the flow network) to such teacher-only runs. ``mirrored`` adds every
    stereo sequence played mirrored (cameras swapped, images flipped: a left turn becomes a right turn), ``synthetic``
    that many rendered streets whose labels are their exact flow and disparity.
    ``disparity_input`` builds a new model's disparity network on the left image (the paper) or on the stereo pair.
    Schedule: Adam at ``lr``, multiplied by ``lr_gamma`` at each fraction of the run in ``lr_decay_at``
    (Monodepth's halving at 30 and 40 of 50 epochs).
    """

    data: list[str]
    out: str
    sequences: list[str] | None = None
    exclude: list[str] = field(default_factory=list)
    paper_exclusions: bool = True  # for KITTI raw roots: Eigen test, KITTI 2012/2015 frames
    exclude_radius: int = 0
    cameras: str = "auto"
    size: tuple[int, int] = (448, 128)
    channels: int | None = None  # None: 1 if every training image is grey, else 3
    resize: str = "area"
    max_gap: int = 1
    max_pairs: int | None = None  # keep at most this many pairs, evenly spread (adaptation on a long sequence)
    batch_size: int = 4
    epochs: int = PAPER_EPOCHS
    steps: int | None = None
    time_limit_s: float | None = None  # stop (and save) once training has run this long
    refine_from_epoch: int = PAPER_REFINE_FROM_EPOCH
    refine_from_step: int | None = None
    refinement: bool = True
    lr: float = 1e-4
    lr_decay_at: tuple[float, ...] = (0.6, 0.8)
    lr_gamma: float = 0.5
    grad_clip: float = 10.0
    augment: bool = True
    seed: int = 0
    device: str = "auto"
    amp: str = "auto"  # bf16 autocast of the networks: auto (on CUDA and on CPUs with AVX512-BF16 / AMX), on, off
    channels_last: bool = True  # NHWC convolutions: 1.4x faster forward + backward on the CPU here, and on CUDA
    workers: int | None = None  # None: 0 on CPU, min(8, cores) on CUDA
    threads: int | None = None  # torch CPU threads (None: torch's default)
    log_every: int = 10
    image_every: int = 200
    checkpoint_every: int = 500
    resume: bool = False
    init: str | None = None  # start from these weights (not their optimizer state)
    confine_to: str | None = None  # every frame read must lie inside this folder (the service's adaptation jobs)
    max_pixels: int | None = None  # frames declaring more pixels are refused (the service's max_frame_pixels)
    tensorboard: bool = True
    progress: bool = True
    ransac_hypotheses: int = 100
    ransac_threshold: float = 1.0
    ransac_max_points: int | None = 8192
    teacher: bool = False
    teacher_weight: float = 1.0
    photometric_from_step: int = 0
    flow_sequences: list[str] = field(default_factory=list)  # left-only sequences for the flow network (teacher only)
    mirrored: bool = False  # each stereo sequence also played mirrored (sources.mirrored_source)
    synthetic: int = 0  # synthetic streets with exact labels mixed in (synthetic_sources; needs the teacher)
    geometric_augment: bool = False  # teacher phase: random zoom-and-crop and mirrored flow pairs (augment.zoom_augment)
    # teacher phase: this fraction of the flow samples pre-warped by a guess, labelled with the residual
    # (augment.guess_augment), as the pipeline's guided flow runs the network
    guided_inputs: float = 0.0
    disparity_input: str = "left"
    loss: LossConfig = field(default_factory=LossConfig)
