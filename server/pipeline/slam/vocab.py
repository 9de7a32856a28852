"""ORB vocabularies in ORB-SLAM3's text format (DBoW2's `loadFromTextFile`).

`build_vocabulary` trains one from images: ORB features (OpenCV), a hierarchical k-majority
tree (k branches, L levels, Hamming distance on the 256-bit descriptors), IDF weights on
the leaves (log of images / images holding the word). `check_vocabulary` reads the header
and the first nodes, because ORB-SLAM3 calls exit(-1) on a bad header.

File format: a header line `k L scoring weighting` (0 0 = L1 norm, TF-IDF), then one line
per node after the root, in breadth-first order: `parent is_leaf b0 .. b31 weight`. Node
ids are the line order (root = 0), so a parent always precedes its children. No newline
after the last node: the loader reads one more (garbage) node from a trailing empty line.
ORB-SLAM3 groups features 4 levels above the leaves, so L must be at least 5.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable
from pathlib import Path

import cv2
import numpy as np

from shared.manifest import write_atomic

DESCRIPTOR_BYTES = 32
MIN_LEVELS = 5  # ORB-SLAM3 builds its feature vectors 4 levels up from the leaves


class VocabularyError(ValueError):
    """A vocabulary file that ORB-SLAM3 would reject (or die on)."""


def orb_descriptors(gray: np.ndarray, n_features: int = 1000) -> np.ndarray:
    """(N, 32) uint8 ORB descriptors of one grey image (ORB-SLAM3's pyramid: 1.2, 8 levels)."""
    orb = cv2.ORB_create(nfeatures=n_features, scaleFactor=1.2, nlevels=8, fastThreshold=7)
    _, desc = orb.detectAndCompute(gray, None)
    return desc if desc is not None else np.zeros((0, DESCRIPTOR_BYTES), np.uint8)


def _hamming(bits: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """(N, k) Hamming distances between 0/1 float rows (|a| + |c| - 2 a.c)."""
    return bits.sum(1, keepdims=True) + centres.sum(1)[None, :] - 2.0 * bits @ centres.T


def _k_majority(bits: np.ndarray, k: int, rng: np.random.Generator, iterations: int = 6):
    """Cluster 0/1 rows into k groups: k-means++ seeds, then majority-vote centres."""
    n = len(bits)
    centres = [bits[rng.integers(n)]]
    dist = _hamming(bits, centres[0][None, :])[:, 0]
    for _ in range(1, k):
        p = dist**2
        total = p.sum()
        pick = rng.choice(n, p=p / total) if total > 0 else rng.integers(n)
        centres.append(bits[pick])
        dist = np.minimum(dist, _hamming(bits, bits[pick][None, :])[:, 0])
    c = np.stack(centres)
    labels = np.zeros(n, np.int64)
    for _ in range(iterations):
        labels = _hamming(bits, c).argmin(1)
        new = np.stack(
            [
                (bits[labels == j].mean(0) >= 0.5).astype(np.float32)
                if np.any(labels == j)
                else c[j]
                for j in range(k)
            ]
        )
        if np.array_equal(new, c):
            break
        c = new
    return c, labels


def build_tree(
    descriptors: np.ndarray, k: int = 10, levels: int = 6, seed: int = 0
) -> tuple[list[int], list[np.ndarray], np.ndarray]:
    """Breadth-first nodes (parent per node, descriptor bits per node) and each input
    descriptor's leaf node id. Node 0 is the root (parent -1)."""
    rng = np.random.default_rng(seed)
    bits = np.unpackbits(descriptors, axis=1).astype(np.float32)
    parents: list[int] = [-1]
    node_bits: list[np.ndarray] = [np.zeros(bits.shape[1], np.float32)]
    leaf_of = np.zeros(len(bits), np.int64)
    queue = deque([(0, np.arange(len(bits)), 0)])
    while queue:
        node, idx, level = queue.popleft()
        if level == levels:
            leaf_of[idx] = node
            continue
        if len(idx) <= k:  # each descriptor becomes its own word
            groups = [(bits[i], np.array([i])) for i in idx]
        else:
            centres, labels = _k_majority(bits[idx], k, rng)
            groups = [(centres[j], idx[labels == j]) for j in range(k) if np.any(labels == j)]
        for centre, members in groups:
            parents.append(node)
            node_bits.append(centre)
            child = len(parents) - 1
            if len(members) == 1 or level + 1 == levels:
                leaf_of[members] = child
                queue.append((child, members, levels))  # marks the leaf
            else:
                queue.append((child, members, level + 1))
    return parents, node_bits, leaf_of


def idf_weights(leaf_of: np.ndarray, image_of: np.ndarray, n_nodes: int) -> np.ndarray:
    """log(images / images containing the word) per node (0 for inner nodes)."""
    n_images = int(image_of.max()) + 1 if len(image_of) else 1
    pairs = np.unique(np.stack([leaf_of, image_of], 1), axis=0)
    counts = np.bincount(pairs[:, 0], minlength=n_nodes)
    with np.errstate(divide="ignore"):
        w = np.where(counts > 0, np.log(n_images / np.maximum(counts, 1)), 0.0)
    return w


def vocabulary_text(
    parents: list[int], node_bits: list[np.ndarray], weights: np.ndarray, k: int, levels: int
) -> str:
    is_parent = np.zeros(len(parents), bool)
    is_parent[[p for p in parents if p >= 0]] = True
    lines = [f"{k} {levels} 0 0"]
    for nid in range(1, len(parents)):
        desc = np.packbits(node_bits[nid].astype(np.uint8))
        leaf = 0 if is_parent[nid] else 1
        weight = weights[nid] if leaf else 0.0
        lines.append(f"{parents[nid]} {leaf} {' '.join(map(str, desc))} {weight:.6f}")
    return "\n".join(lines)  # no trailing newline (see the module docstring)


def build_vocabulary(
    images: Iterable[np.ndarray],
    out: Path,
    *,
    k: int = 10,
    levels: int = 6,
    n_features: int = 1000,
    seed: int = 0,
) -> dict:
    """Train a vocabulary from grey images and write it to `out`; returns its figures."""
    if levels < MIN_LEVELS:
        raise VocabularyError(f"levels must be at least {MIN_LEVELS} (ORB-SLAM3 looks 4 up)")
    descs, image_of = [], []
    for i, gray in enumerate(images):
        d = orb_descriptors(gray, n_features)
        descs.append(d)
        image_of.append(np.full(len(d), i, np.int64))
    if not descs or sum(len(d) for d in descs) < k:
        raise VocabularyError("too few ORB features in the images to train a vocabulary")
    d = np.concatenate(descs)
    parents, node_bits, leaf_of = build_tree(d, k, levels, seed)
    weights = idf_weights(leaf_of, np.concatenate(image_of), len(parents))
    text = vocabulary_text(parents, node_bits, weights, k, levels)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    write_atomic(Path(out), text.encode())
    leaves = int(len(np.unique(leaf_of)))
    return {
        "images": len(descs),
        "descriptors": int(len(d)),
        "nodes": len(parents),
        "words": leaves,
        "stop_words": int(np.sum(weights[np.unique(leaf_of)] == 0)),
    }


def check_vocabulary(path: Path, probe_lines: int = 50) -> None:
    """Raise VocabularyError unless the header and first nodes parse as ORB-SLAM3 expects."""
    try:
        with open(path, encoding="ascii") as f:
            header = f.readline().split()
            nodes = [f.readline() for _ in range(probe_lines)]
    except (OSError, UnicodeDecodeError) as exc:
        raise VocabularyError(f"{path}: not a readable text vocabulary ({exc})") from exc
    try:
        k, levels, scoring, weighting = (int(x) for x in header)
    except ValueError:
        raise VocabularyError(
            f"{path}: first line must be 'k L scoring weighting', got {' '.join(header)!r}"
        ) from None
    if not (0 < k <= 20 and 1 <= levels <= 10 and 0 <= scoring <= 5 and 0 <= weighting <= 3):
        raise VocabularyError(f"{path}: header values out of range ({' '.join(header)})")
    if levels < MIN_LEVELS:
        raise VocabularyError(f"{path}: depth {levels} < {MIN_LEVELS}: ORB-SLAM3 loses tracking")
    for n, line in enumerate(x for x in nodes if x.strip()):
        fields = line.split()
        if len(fields) != 3 + DESCRIPTOR_BYTES or int(fields[0]) > n:
            raise VocabularyError(f"{path}: node line {n + 2} is not 'parent leaf 32 bytes weight'")


IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"}


def training_images(
    paths: list[Path], frames_per_video: int = 60, width: int | None = 960
) -> Iterable[np.ndarray]:
    """Grey images from image files and evenly spaced frames of videos (resized to `width`)."""
    import av

    def sized(gray: np.ndarray) -> np.ndarray:
        if width is None or gray.shape[1] == width:
            return gray
        h = round(gray.shape[0] * width / gray.shape[1])
        return cv2.resize(gray, (width, h), interpolation=cv2.INTER_AREA)

    for path in map(Path, paths):
        if path.suffix.lower() in IMAGE_SUFFIXES:
            gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
            if gray is None:
                raise VocabularyError(f"{path}: not a readable image")
            yield sized(gray)
            continue
        try:
            with av.open(str(path)) as container:
                stream = container.streams.video[0]
                total = stream.frames or 0
                step = max(1, total // frames_per_video) if total else 1
                for i, frame in enumerate(container.decode(stream)):
                    if i % step == 0:
                        yield sized(frame.to_ndarray(format="gray"))
        except (av.error.FFmpegError, IndexError) as exc:
            raise VocabularyError(f"{path}: not a readable video or image ({exc})") from exc
