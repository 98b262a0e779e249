"""A DBoW2 ORB vocabulary of our own for the ORB-SLAM3 peer, trained on frames no evaluation uses.

ORB-SLAM3 needs a bag-of-words vocabulary (``ORBvoc.txt``), which it uses for relocalisation, loop closure and
the keyframe matching of local mapping. The official file cannot be fetched here, so this module trains one the
way DBoW2 does: ORB descriptors (OpenCV's ORB, set up like ORB-SLAM's extractor: 2000 features, 8 levels, scale
1.2) of every left frame of KITTI 07 (``kitti_odom_07_mono_f000-159``: left-only, so no stereo benchmark and no
odometry evaluation reads it), clustered into a tree of ``k = 10`` branches and ``L = 6`` levels by k-means++
seeding and k-majority iterations on the binary descriptors (Hamming distance), leaves weighted by IDF (TF-IDF
scoring, L1 norm), written in DBoW2's text format (``TemplatedVocabulary::saveToTextFile`` in ORB-SLAM's fork):

* the first line ``k L scoring weighting`` (``10 6 0 0``: L1 norm, TF-IDF);
* then one line per node except the root, in node-id order (node ``i`` is line ``i + 1``, so a parent always
  comes before its children): ``parent isLeaf d0 ... d31 weight``, the 32 descriptor bytes as integers, the
  IDF weight for a leaf (a word) and 0 for an inner node.

The file is cached (``vocabulary_path``: under ``$XDG_CACHE_HOME/hybrid-egomotion`` or
``~/.cache/hybrid-egomotion``) and rebuilt only when missing. ``python -m egomotion.baselines.orb_vocabulary``
builds it (about a minute on 2 cores) and prints where it is.
"""
from __future__ import annotations

import argparse
import hashlib
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..files import write_atomically

DESCRIPTOR_BYTES = 32  # ORB: 256 bits
SCORING_L1, WEIGHTING_TF_IDF = 0, 0  # DBoW2's ScoringType::L1_NORM, WeightingType::TF_IDF
TRAINING_FOLDER = "kitti_odom_07_mono_f000-159"  # left-only frames: no stereo benchmark reads them
TRAINING_SEQUENCE = "07"
TRAINER_VERSION = 2  # part of the cache key: a change to how the tree is trained makes a new file


class VocabularyError(ValueError):
    """A vocabulary file is malformed, or its training frames cannot be read."""


@dataclass
class VocabularyConfig:
    """How the vocabulary is trained (the defaults are ORBvoc.txt's shape and ORB-SLAM's KITTI extractor)."""

    k: int = 10  # branching factor
    levels: int = 6  # depth L
    features: int = 2000  # ORB features a frame (ORB-SLAM's KITTI settings use 2000)
    scale_factor: float = 1.2
    pyramid_levels: int = 8
    fast_threshold: int = 20
    max_iterations: int = 15  # k-majority rounds a node at most (DBoW2 runs to convergence; these converge first)
    seed: int = 0

    def key(self) -> str:
        """A short stable name for the cache file of these settings."""
        text = repr((TRAINER_VERSION, sorted(self.__dict__.items())))
        return hashlib.sha1(text.encode()).hexdigest()[:10]


@dataclass
class Vocabulary:
    """A vocabulary tree: node 0 is the root; ``parents[i]`` < ``i`` for every other node."""

    k: int
    levels: int
    parents: np.ndarray  # (N,) int, -1 for the root
    descriptors: np.ndarray  # (N, 32) uint8 (the root's is zeros)
    weights: np.ndarray  # (N,) float64, IDF for leaves, 0 for inner nodes
    is_leaf: np.ndarray  # (N,) bool
    scoring: int = SCORING_L1
    weighting: int = WEIGHTING_TF_IDF
    stats: dict = field(default_factory=dict)

    @property
    def words(self) -> int:
        return int(self.is_leaf.sum())


def hamming(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamming distances (n, m) between packed binary descriptors ``a`` (n, 32) and ``b`` (m, 32)."""
    # as four uint64 words a descriptor: one xor and popcount per 64 bits instead of per byte
    a64 = np.ascontiguousarray(a).view(np.uint64)
    b64 = np.ascontiguousarray(b).view(np.uint64)
    return np.bitwise_count(a64[:, None, :] ^ b64[None, :, :]).sum(axis=2, dtype=np.int32)


def _nearest(descriptors: np.ndarray, centers: np.ndarray, chunk: int = 65536) -> tuple[np.ndarray, np.ndarray]:
    labels = np.empty(len(descriptors), dtype=np.int64)
    dists = np.empty(len(descriptors), dtype=np.int32)
    for start in range(0, len(descriptors), chunk):  # chunks bound the (n, k, 4) intermediate
        d = hamming(descriptors[start:start + chunk], centers)
        labels[start:start + chunk] = d.argmin(axis=1)
        dists[start:start + chunk] = d.min(axis=1)
    return labels, dists


def _majority(bits: np.ndarray) -> np.ndarray:
    """DBoW2's mean of binary descriptors: each bit set where more than half the members have it."""
    return np.packbits(2 * bits.sum(axis=0, dtype=np.int32) > len(bits))


def _kmeans_pp_seeds(descriptors: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """k-means++ seeding (as DBoW2's ``initiateClustersKMpp``): each next seed drawn with probability D(x)^2,
    D the Hamming distance to the nearest seed so far."""
    centers = [descriptors[rng.integers(len(descriptors))]]
    closest = hamming(descriptors, centers[0][None]).ravel().astype(np.float64) ** 2
    while len(centers) < k:
        total = closest.sum()
        if total == 0:  # every descriptor equals a center already: fewer clusters
            break
        pick = descriptors[rng.choice(len(descriptors), p=closest / total)]
        centers.append(pick)
        closest = np.minimum(closest, hamming(descriptors, pick[None]).ravel().astype(np.float64) ** 2)
    return np.stack(centers)


def k_majority(descriptors: np.ndarray, k: int, rng: np.random.Generator,
               max_iterations: int = 15) -> tuple[np.ndarray, np.ndarray]:
    """Cluster binary descriptors into at most ``k`` groups: (centers (c, 32), labels (n,)); no empty group."""
    centers = _kmeans_pp_seeds(descriptors, k, rng)
    bits = np.unpackbits(descriptors, axis=1)
    labels = None
    for _ in range(max_iterations):
        new_labels, _ = _nearest(descriptors, centers)
        if labels is not None and np.array_equal(new_labels, labels):
            break
        labels = new_labels
        used = np.unique(labels)
        centers = np.stack([_majority(bits[labels == c]) for c in used])
        labels = np.searchsorted(used, labels)  # renumber: a center left without members is dropped
    labels, _ = _nearest(descriptors, centers)
    used = np.unique(labels)
    return centers[used], np.searchsorted(used, labels)


def build_tree(descriptors: np.ndarray, image_ids: np.ndarray, config: VocabularyConfig) -> Vocabulary:
    """The vocabulary tree of ``descriptors`` (n, 32) uint8 taken from images ``image_ids`` (n,).

    As DBoW2's ``HKmeansStep``: a node with at most ``k`` descriptors gets one child per descriptor, a node with
    one descriptor is a leaf (a word) at any depth, and no node goes deeper than ``levels``. Each word's weight is
    its IDF, ``log(N / n_i)`` (N training images, n_i of them with a descriptor in the word).
    """
    if descriptors.ndim != 2 or descriptors.shape[1] != DESCRIPTOR_BYTES or descriptors.dtype != np.uint8:
        raise VocabularyError(f"descriptors must be (n, {DESCRIPTOR_BYTES}) uint8, got {descriptors.shape} "
                              f"{descriptors.dtype}")
    rng = np.random.default_rng(config.seed)
    parents, nodes, members = [-1], [np.zeros(DESCRIPTOR_BYTES, np.uint8)], [np.arange(len(descriptors))]
    stack = [(0, 0)]  # (node, its level): depth first, as DBoW2
    while stack:
        node, level = stack.pop()
        idx = members[node]
        if level >= config.levels or len(idx) <= 1:
            continue
        if len(idx) <= config.k:
            centers, labels = descriptors[idx], np.arange(len(idx))
        else:
            centers, labels = k_majority(descriptors[idx], config.k, rng, config.max_iterations)
        children = []
        for c, center in enumerate(centers):
            parents.append(node)
            nodes.append(center)
            members.append(idx[labels == c])
            children.append(len(nodes) - 1)
        members[node] = idx[:0]  # an inner node keeps no members (memory)
        stack.extend((child, level + 1) for child in reversed(children))
    parent_array = np.asarray(parents)
    is_leaf = np.ones(len(nodes), dtype=bool)
    is_leaf[parent_array[1:]] = False
    weights = np.zeros(len(nodes))
    total_images = len(np.unique(image_ids))
    for node in np.flatnonzero(is_leaf):
        seen = len(np.unique(image_ids[members[node]]))
        weights[node] = math.log(total_images / seen) if seen else 0.0
    return Vocabulary(config.k, config.levels, parent_array, np.stack(nodes), weights, is_leaf,
                      stats={"descriptors": len(descriptors), "images": total_images})


def write_text(vocabulary: Vocabulary, path: str | Path) -> None:
    """Write ``vocabulary`` in DBoW2's text format (atomically: a half-written file is never left as the cache)."""
    path = Path(path)
    lines = [f"{vocabulary.k} {vocabulary.levels} {vocabulary.scoring} {vocabulary.weighting}"]
    for i in range(1, len(vocabulary.parents)):
        descriptor = " ".join(map(str, vocabulary.descriptors[i].tolist()))
        lines.append(f"{vocabulary.parents[i]} {int(vocabulary.is_leaf[i])} {descriptor} {vocabulary.weights[i]:.6g}")
    # No newline after the last node: DBoW2's loader reads until eof and would turn a trailing empty line into
    # an extra, empty child of the root.
    write_atomically(path, "\n".join(lines))


def read_text(path: str | Path) -> Vocabulary:
    """Parse a DBoW2 text vocabulary, checking what the C++ loader assumes (``VocabularyError`` naming the line)."""
    path = Path(path)
    if not path.is_file():
        raise VocabularyError(f"vocabulary file not found: {path}")
    lines = path.read_text().splitlines()
    try:
        k, levels, scoring, weighting = (int(v) for v in lines[0].split())
    except (IndexError, ValueError):
        raise VocabularyError(f"{path}:1: header must be 'k L scoring weighting'") from None
    if not (2 <= k <= 20 and 1 <= levels <= 10 and 0 <= scoring <= 5 and 0 <= weighting <= 3):
        raise VocabularyError(f"{path}:1: k={k} L={levels} scoring={scoring} weighting={weighting} out of range")
    parents, descriptors, weights, leaves = [-1], [np.zeros(DESCRIPTOR_BYTES, np.uint8)], [0.0], [False]
    for lineno, line in enumerate(lines[1:], start=2):
        fields = line.split()
        if len(fields) != DESCRIPTOR_BYTES + 3:
            raise VocabularyError(f"{path}:{lineno}: expected {DESCRIPTOR_BYTES + 3} fields "
                                  f"(parent isLeaf 32 bytes weight), found {len(fields)}")
        try:
            parent, leaf = int(fields[0]), int(fields[1])
            data = [int(v) for v in fields[2:-1]]
            weight = float(fields[-1])
        except ValueError:
            raise VocabularyError(f"{path}:{lineno}: non-numeric field") from None
        node = lineno - 1
        if not 0 <= parent < node or leaves[parent]:
            raise VocabularyError(f"{path}:{lineno}: node {node} has parent {parent}, which is not an earlier inner node")
        if leaf not in (0, 1) or not all(0 <= v <= 255 for v in data) or not math.isfinite(weight):
            raise VocabularyError(f"{path}:{lineno}: isLeaf must be 0/1, bytes 0-255 and the weight finite")
        parents.append(parent)
        descriptors.append(np.array(data, dtype=np.uint8))
        weights.append(weight)
        leaves.append(bool(leaf))
    if len(parents) < 2:
        raise VocabularyError(f"{path}: no nodes after the header")
    return Vocabulary(k, levels, np.asarray(parents), np.stack(descriptors), np.asarray(weights),
                      np.asarray(leaves), scoring, weighting)


def training_frames(data_root: str | Path) -> list[Path]:
    """The left frames the vocabulary is trained on (every frame of ``TRAINING_FOLDER``), in order."""
    folder = Path(data_root) / TRAINING_FOLDER / "sequences" / TRAINING_SEQUENCE / "image_0"
    frames = sorted(folder.glob("*.png"))
    if not frames:
        raise VocabularyError(f"no training frames in {folder} (the vocabulary is trained on {TRAINING_FOLDER}; "
                              f"give the shared data folder that holds it)")
    return frames


def orb_descriptors(paths: list[Path], config: VocabularyConfig) -> tuple[np.ndarray, np.ndarray]:
    """ORB descriptors of every image and the index of the image each came from."""
    orb = cv2.ORB_create(nfeatures=config.features, scaleFactor=config.scale_factor, nlevels=config.pyramid_levels,
                         fastThreshold=config.fast_threshold)
    out, ids = [], []
    for i, path in enumerate(paths):
        image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if image is None:
            raise VocabularyError(f"unreadable training frame: {path}")
        _, desc = orb.detectAndCompute(image, None)
        if desc is not None:
            out.append(desc)
            ids.append(np.full(len(desc), i))
    if not out:
        raise VocabularyError("no ORB features in the training frames")
    return np.concatenate(out), np.concatenate(ids)


def default_data_root() -> str:
    """The shared data folder as the benchmarks find it: ``$EGOMOTION_SHARED_DATA``, else ``../shared/data``."""
    return os.environ.get("EGOMOTION_SHARED_DATA", os.path.join("..", "shared", "data"))


def cache_dir() -> Path:
    """Where built vocabularies are kept: ``$XDG_CACHE_HOME/hybrid-egomotion`` or ``~/.cache/hybrid-egomotion``."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "hybrid-egomotion"


def vocabulary_path(data_root: str | Path, config: VocabularyConfig | None = None, rebuild: bool = False,
                    log=None) -> Path:
    """The cached vocabulary file for ``config``, trained from ``data_root`` first when it is missing."""
    config = config or VocabularyConfig()
    path = cache_dir() / f"orbvoc-kitti{TRAINING_SEQUENCE}-k{config.k}L{config.levels}-{config.key()}.txt"
    if path.is_file() and not rebuild:
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    descriptors, image_ids = orb_descriptors(training_frames(data_root), config)
    vocabulary = build_tree(descriptors, image_ids, config)
    write_text(vocabulary, path)
    if log:
        log(f"built {path}: {vocabulary.words} words, {len(vocabulary.parents)} nodes from "
            f"{len(descriptors)} descriptors of {vocabulary.stats['images']} frames in "
            f"{time.perf_counter() - started:.0f} s")
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Build (once) and print the path of the ORB-SLAM3 vocabulary.")
    parser.add_argument("--data", default=default_data_root(),
                        help=f"folder holding {TRAINING_FOLDER} (default: $EGOMOTION_SHARED_DATA or ../shared/data)")
    parser.add_argument("--rebuild", action="store_true", help="train again even if the cached file exists")
    args = parser.parse_args(argv)
    try:
        path = vocabulary_path(args.data, rebuild=args.rebuild, log=lambda m: print(m, file=sys.stderr))
    except VocabularyError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
