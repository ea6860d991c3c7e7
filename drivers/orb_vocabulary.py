"""Site-specific ORB bag-of-words vocabularies in the DBoW2 text format ORB-SLAM3 loads.

ORB-SLAM2/3 (the eye-in-hand VO of the thesis, P-I, P-II, P-IV: ORB-SLAM2 Stereo on the
boom-tip ZED; P-I describes its DBoW2 relocalisation) needs a vocabulary for keyframe
bag-of-words matching, relocalisation and loop closing.  The stock ``ORBvoc.txt`` cannot
be fetched on the gateway's network, and a vocabulary trained on the site's own rock faces
describes them better anyway, so this module trains one: ORB descriptors from sample
images, a hierarchical k-means tree with k-majority centres under Hamming distance (what
DBoW2's ``TemplatedVocabulary::create`` does with ``FORB``; written here because no
maintained Python package trains DBoW2 vocabularies), and IDF leaf weights.
:func:`check_vocabulary_file` guards ORB-SLAM3, whose loader loops forever on a token it
cannot parse.

Text format (DBoW2 ``TemplatedVocabulary::loadFromTextFile`` as shipped with ORB-SLAM2/3):
the first line is ``k L scoring weighting`` (``0 <= k <= 20``, ``1 <= L <= 10``,
``scoring`` 0..5 with 0 = L1, ``weighting`` 0..3 with 0 = TF-IDF); then one line per node
but the root, in id order 1, 2, ... (the root is node 0): ``parent_id is_leaf d0 ... d31
weight`` with the 32 descriptor bytes in decimal.  A parent must come before its
children.  The loader reads lines until end of file, so a trailing empty line would add
a bogus node: :func:`save_vocabulary` writes none.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = [
    "OrbVocabulary",
    "VocabularyError",
    "extract_orb_descriptors",
    "train_vocabulary",
    "save_vocabulary",
    "load_vocabulary",
    "check_vocabulary_file",
    "DESCRIPTOR_BYTES",
]

DESCRIPTOR_BYTES = 32
SCORING_L1 = 0
WEIGHTING_TF_IDF = 0
# The limits DBoW2's loader checks before it accepts a header.
_K_MAX, _L_MIN, _L_MAX, _SCORING_MAX, _WEIGHTING_MAX = 20, 1, 10, 5, 3
_POPCOUNT = np.array([bin(i).count("1") for i in range(256)], dtype=np.uint8)


class VocabularyError(ValueError):
    """A vocabulary file or training input is unusable; the message names what and where."""


@dataclass(frozen=True)
class OrbVocabulary:
    """A DBoW2 tree: node 0 is the root (not stored in files), nodes 1.. in file order."""

    k: int
    levels: int
    parent: np.ndarray  # (n_nodes,) int; parent[0] = -1
    is_leaf: np.ndarray  # (n_nodes,) bool
    descriptors: np.ndarray  # (n_nodes, 32) uint8; root's is zeros
    weights: np.ndarray  # (n_nodes,) float; IDF for leaves, 0 elsewhere
    scoring: int = SCORING_L1
    weighting: int = WEIGHTING_TF_IDF

    @property
    def n_words(self) -> int:
        return int(self.is_leaf.sum())

    def transform(self, descriptors: np.ndarray) -> np.ndarray:
        """Word index (0-based, in leaf order) of each descriptor, descending the tree as DBoW2 does."""
        d = _as_descriptors(descriptors, "descriptors")
        children: dict[int, np.ndarray] = {}
        order = np.argsort(self.parent[1:], kind="stable") + 1
        for pid, start, count in zip(*np.unique(self.parent[order], return_index=True, return_counts=True)):
            children[int(pid)] = order[start : start + count]
        word_of_node = np.full(len(self.parent), -1)
        word_of_node[np.nonzero(self.is_leaf)[0]] = np.arange(self.n_words)
        node = np.zeros(len(d), dtype=int)
        # All descriptors descend together, one level per pass; ties go to the first child, as in DBoW2.
        for _level in range(self.levels + 1):
            moved = False
            for pid in np.unique(node):
                kids = children.get(int(pid))
                if kids is None:
                    continue
                at = np.nonzero(node == pid)[0]
                node[at] = kids[np.argmin(_hamming(d[at], self.descriptors[kids]), axis=1)]
                moved = True
            if not moved:
                break
        return word_of_node[node]


def _as_descriptors(d, name: str) -> np.ndarray:
    a = np.asarray(d)
    if a.ndim != 2 or a.shape[1] != DESCRIPTOR_BYTES or a.dtype != np.uint8:
        raise VocabularyError(
            f"{name} must be a (N, {DESCRIPTOR_BYTES}) uint8 array of ORB descriptors, "
            f"got shape {a.shape} dtype {a.dtype}"
        )
    return a


def _hamming(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(len(a), len(b)) Hamming distances between packed binary descriptors."""
    return _POPCOUNT[a[:, None, :] ^ b[None, :, :]].sum(axis=2, dtype=np.int32)


def extract_orb_descriptors(images: Iterable[np.ndarray], n_features: int = 1000) -> tuple[np.ndarray, np.ndarray]:
    """ORB descriptors of every image (grey uint8) with the image index of each one.

    The detector mirrors ORB-SLAM's extractor settings (8 levels, scale 1.2, FAST 20) so the
    words describe the features the tracker will compute.
    """
    import cv2

    if n_features < 10:
        raise VocabularyError(f"n_features must be at least 10, got {n_features}")
    # OpenCV's stubs omit the ORB factory
    orb = cv2.ORB_create(nfeatures=int(n_features), scaleFactor=1.2, nlevels=8, fastThreshold=20)  # type: ignore[attr-defined]
    all_desc, all_img = [], []
    for index, image in enumerate(images):
        img = np.asarray(image)
        if img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        if img.ndim != 2 or img.dtype != np.uint8:
            raise VocabularyError(f"image {index} must be grey or BGR uint8, got shape {img.shape} dtype {img.dtype}")
        _kps, desc = orb.detectAndCompute(img, None)
        if desc is not None and len(desc):
            all_desc.append(desc)
            all_img.append(np.full(len(desc), index, dtype=np.int32))
    if not all_desc:
        raise VocabularyError("no ORB features in any image (blank or too small images?)")
    return np.concatenate(all_desc), np.concatenate(all_img)


def _kmeans_pp_seeds(desc: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    # k-means++ seeding as DBoW2's HKMeansStepPP: each new centre drawn with probability
    # proportional to the squared distance to the nearest centre so far.
    centres = [int(rng.integers(len(desc)))]
    nearest = _hamming(desc, desc[centres[0]][None, :])[:, 0].astype(float)
    while len(centres) < k:
        p = nearest**2
        total = p.sum()
        if total <= 0:
            break  # all remaining descriptors equal a centre
        centres.append(int(rng.choice(len(desc), p=p / total)))
        nearest = np.minimum(nearest, _hamming(desc, desc[centres[-1]][None, :])[:, 0])
    return desc[centres].copy()


def _k_majority(desc: np.ndarray, k: int, rng: np.random.Generator, max_iterations: int = 15) -> list[np.ndarray]:
    """Index groups of one k-majority clustering (Hamming k-means with bitwise-majority centres)."""
    centres = _kmeans_pp_seeds(desc, k, rng)
    bits = np.unpackbits(desc, axis=1)
    assignment = None
    for _ in range(max_iterations):
        new_assignment = np.argmin(_hamming(desc, centres), axis=1)
        if assignment is not None and np.array_equal(new_assignment, assignment):
            break
        assignment = new_assignment
        for c in range(len(centres)):
            members = assignment == c
            if members.any():
                centres[c] = np.packbits(bits[members].mean(axis=0) >= 0.5)
    return [np.flatnonzero(np.asarray(assignment == c)) for c in range(len(centres)) if np.any(assignment == c)]


def train_vocabulary(
    descriptors: np.ndarray, image_index: np.ndarray, *, k: int = 10, levels: int = 4, seed: int = 0
) -> OrbVocabulary:
    """Hierarchical k-majority tree of ``descriptors``; leaf weight ``log(N_images / n_i)``.

    ``image_index[j]`` is the image descriptor ``j`` came from (for the IDF).  A node with
    ``k`` descriptors or fewer gets one child per descriptor, as DBoW2 does.
    """
    desc = _as_descriptors(descriptors, "descriptors")
    img = np.asarray(image_index).reshape(-1)
    if len(img) != len(desc):
        raise VocabularyError(f"image_index has {len(img)} entries for {len(desc)} descriptors")
    if not 2 <= k <= _K_MAX:
        raise VocabularyError(f"k (branching factor) must be within 2..{_K_MAX}, got {k}")
    if not _L_MIN <= levels <= _L_MAX:
        raise VocabularyError(f"levels must be within {_L_MIN}..{_L_MAX}, got {levels}")
    if len(desc) < k:
        raise VocabularyError(f"need at least k={k} descriptors to train, got {len(desc)}")
    rng = np.random.default_rng(seed)
    parent, is_leaf, node_desc, members = [-1], [False], [np.zeros(DESCRIPTOR_BYTES, np.uint8)], [np.arange(len(desc))]
    node_level = [0]
    queue = [0]  # breadth first, so every parent precedes its children in the file
    while queue:
        node = queue.pop(0)
        idx = members[node]
        if node_level[node] >= levels or len(idx) == 0:
            is_leaf[node] = True
            continue
        if len(idx) <= k:
            groups = [idx[i : i + 1] for i in range(len(idx))]
        else:
            groups = [idx[g] for g in _k_majority(desc[idx], k, rng)]
        # One group: the descriptors are all alike; its single child is a word at once.
        child_level = levels if len(groups) == 1 else node_level[node] + 1
        for g in groups:
            bits = np.unpackbits(desc[g], axis=1)
            parent.append(node)
            is_leaf.append(False)
            node_desc.append(np.packbits(bits.mean(axis=0) >= 0.5))
            members.append(g)
            node_level.append(child_level)
            queue.append(len(parent) - 1)
    is_leaf_a = np.array(is_leaf)
    is_leaf_a[0] = False
    vocabulary = OrbVocabulary(
        k=k,
        levels=levels,
        parent=np.array(parent),
        is_leaf=is_leaf_a,
        descriptors=np.array(node_desc, dtype=np.uint8),
        weights=np.zeros(len(parent)),
    )
    # IDF as DBoW2's setNodeWeights: over the words the descriptors are transformed to
    # (the tree descent), which can differ from the cluster a descriptor was trained in.
    words = vocabulary.transform(desc)
    n_images = int(len(np.unique(img)))
    leaves = np.nonzero(is_leaf_a)[0]
    pairs = np.unique(np.column_stack((words, img)), axis=0)
    images_per_word = np.bincount(pairs[:, 0], minlength=len(leaves))
    seen = images_per_word > 0
    vocabulary.weights[leaves[seen]] = np.log(n_images / images_per_word[seen])
    return vocabulary


def save_vocabulary(vocabulary: OrbVocabulary, path: str | Path) -> None:
    """Write the DBoW2 text file (no trailing newline: DBoW2 would read it as one more node)."""
    v = vocabulary
    lines = [f"{v.k} {v.levels} {v.scoring} {v.weighting}"]
    for node in range(1, len(v.parent)):
        d = " ".join(str(int(x)) for x in v.descriptors[node])
        lines.append(f"{int(v.parent[node])} {int(bool(v.is_leaf[node]))} {d} {float(v.weights[node]):.9g}")
    Path(path).write_text("\n".join(lines))


# One node line as DBoW2's stream parser reads it without failing: a token it cannot parse
# sets the stream's fail bit, and its `while (!f.eof())` loop then never ends.
# DBoW2's own saveToTextFile puts two spaces before the weight; any blanks are accepted.
_BAD_NODE_LINE = re.compile(
    rb"^(?![ \t]*\d+[ \t]+[01](?:[ \t]+\d{1,3}){32}[ \t]+"
    rb"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?[ \t]*\r?$).*$",
    re.MULTILINE,
)


def check_vocabulary_file(path: str | Path) -> None:
    """Fast check (a regular expression over the file, seconds for the stock 139 MB
    ``ORBvoc.txt``) that ORB-SLAM3's loader will neither hang nor crash on ``path``: header
    in range, every node line ``parent is_leaf d0..d31 weight``.  Raises
    :class:`VocabularyError` naming the first bad line."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise VocabularyError(f"{path}: cannot read the vocabulary: {exc.strerror}") from None
    head, _, body = data.partition(b"\n")
    try:
        k, levels, scoring, weighting = (int(x) for x in head.decode("ascii").split())
    except (UnicodeDecodeError, ValueError):
        raise VocabularyError(
            f"{path}:1: not a DBoW2 text vocabulary (first line must be 'k L scoring weighting', got {head[:60]!r})"
        ) from None
    if not (
        0 <= k <= _K_MAX
        and _L_MIN <= levels <= _L_MAX
        and 0 <= scoring <= _SCORING_MAX
        and 0 <= weighting <= _WEIGHTING_MAX
    ):
        raise VocabularyError(
            f"{path}:1: header {head.decode().strip()!r} out of DBoW2's range (k 0..{_K_MAX}, "
            f"L {_L_MIN}..{_L_MAX}, scoring 0..{_SCORING_MAX}, weighting 0..{_WEIGHTING_MAX})"
        )
    body = body[:-1] if body.endswith(b"\n") else body
    if not body:
        raise VocabularyError(f"{path}: no node lines after the header")
    bad = _BAD_NODE_LINE.search(body)
    if bad is not None:
        line = 2 + body.count(b"\n", 0, bad.start())
        raise VocabularyError(
            f"{path}:{line}: not a node line 'parent_id is_leaf d0 ... d31 weight': {bad.group(0)[:80]!r}"
        )


def load_vocabulary(path: str | Path) -> OrbVocabulary:
    """Read and check a DBoW2 text vocabulary; raises :class:`VocabularyError` naming the line."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise VocabularyError(f"{path}: cannot read the vocabulary: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise VocabularyError(f"{path}: not a text vocabulary (binary file? expected the DBoW2 text format)") from None
    lines = text.split("\n")
    if lines and lines[-1].strip() == "":
        lines.pop()  # one final newline is tolerated here (ORB-SLAM3 would add a dummy node for it)
    if not lines:
        raise VocabularyError(f"{path}: empty file; expected a header 'k L scoring weighting'")
    head = lines[0].split()
    try:
        k, levels, scoring, weighting = (int(x) for x in head)
    except ValueError:
        raise VocabularyError(
            f"{path}:1: header must be 4 integers 'k L scoring weighting', got {lines[0]!r}"
        ) from None
    if not (
        0 <= k <= _K_MAX
        and _L_MIN <= levels <= _L_MAX
        and 0 <= scoring <= _SCORING_MAX
        and 0 <= weighting <= _WEIGHTING_MAX
    ):
        raise VocabularyError(
            f"{path}:1: header {lines[0]!r} out of range (k 0..{_K_MAX}, L {_L_MIN}..{_L_MAX}, "
            f"scoring 0..{_SCORING_MAX}, weighting 0..{_WEIGHTING_MAX})"
        )
    n = len(lines)
    parent = np.full(n, -1)
    is_leaf = np.zeros(n, dtype=bool)
    desc = np.zeros((n, DESCRIPTOR_BYTES), dtype=np.uint8)
    weights = np.zeros(n)
    for node in range(1, n):
        parts = lines[node].split()
        where = f"{path}:{node + 1}"
        if len(parts) != DESCRIPTOR_BYTES + 3:
            raise VocabularyError(
                f"{where}: expected {DESCRIPTOR_BYTES + 3} fields 'parent_id is_leaf d0 ... d31 "
                f"weight', got {len(parts)}"
            )
        try:
            pid, leaf = int(parts[0]), int(parts[1])
            values = [int(x) for x in parts[2 : 2 + DESCRIPTOR_BYTES]]
            weight = float(parts[-1])
        except ValueError:
            raise VocabularyError(f"{where}: not an integer/number in {lines[node][:80]!r}") from None
        if not 0 <= pid < node:
            raise VocabularyError(f"{where}: parent id {pid} must name an earlier node (0..{node - 1})")
        if is_leaf[pid]:
            raise VocabularyError(f"{where}: parent {pid} is a leaf")
        if leaf not in (0, 1):
            raise VocabularyError(f"{where}: is_leaf must be 0 or 1, got {leaf}")
        if any(not 0 <= x <= 255 for x in values):
            raise VocabularyError(f"{where}: descriptor bytes must be 0..255")
        if not math.isfinite(weight) or weight < 0:
            raise VocabularyError(f"{where}: weight must be finite and >= 0, got {parts[-1]}")
        parent[node], is_leaf[node], desc[node], weights[node] = pid, bool(leaf), values, weight
    if not is_leaf.any():
        raise VocabularyError(f"{path}: no leaf nodes (words)")
    return OrbVocabulary(
        k=k,
        levels=levels,
        parent=parent,
        is_leaf=is_leaf,
        descriptors=desc,
        weights=weights,
        scoring=scoring,
        weighting=weighting,
    )
