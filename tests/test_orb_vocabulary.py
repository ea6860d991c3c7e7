"""ORB vocabularies: k-majority tree training, the DBoW2 text format (round trip, the exact
layout ORB-SLAM3's loader reads), IDF weights, clear errors on malformed files, and
``hdlr-gateway vo train-vocabulary``.  That ORB-SLAM3 loads and tracks with a trained
vocabulary is tested in test_vo_orbslam3.py."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from test_vo_opencv import synthetic_sequence

from drivers.orb_vocabulary import (
    OrbVocabulary,
    VocabularyError,
    extract_orb_descriptors,
    load_vocabulary,
    save_vocabulary,
    train_vocabulary,
)


@pytest.fixture(scope="module")
def images():
    return [left for left, _right, _T in synthetic_sequence(12, seed=3)]


@pytest.fixture(scope="module")
def trained(images):
    desc, index = extract_orb_descriptors(images, n_features=300)
    return desc, index, train_vocabulary(desc, index, k=6, levels=3, seed=1)


def test_tree_shape_and_idf_weights(trained):
    desc, index, voc = trained
    assert desc.dtype == np.uint8 and desc.shape[1] == 32 and len(index) == len(desc)
    assert voc.parent[0] == -1 and np.all(voc.parent[1:] < np.arange(1, len(voc.parent)))  # parents come first
    children = np.bincount(voc.parent[1:], minlength=len(voc.parent))
    assert children.max() <= 6
    assert np.all(children[voc.is_leaf] == 0) and np.all(children[~voc.is_leaf][1:] > 0)
    assert 36 < voc.n_words <= 6**3
    words = voc.transform(desc)
    n_images = len(np.unique(index))
    for w in np.unique(words)[:20]:  # IDF: log(N / images containing the word)
        n_i = len(np.unique(index[words == w]))
        leaf = np.nonzero(voc.is_leaf)[0][w]
        assert voc.weights[leaf] == pytest.approx(math.log(n_images / n_i))
    assert np.all(voc.weights[~voc.is_leaf] == 0)


def test_text_file_round_trips_in_dbow2_layout(trained, tmp_path):
    _desc, _index, voc = trained
    path = tmp_path / "voc.txt"
    save_vocabulary(voc, path)
    text = path.read_text()
    lines = text.split("\n")
    assert lines[0] == "6 3 0 0"  # k L scoring(L1) weighting(TF-IDF)
    assert not text.endswith("\n")  # DBoW2 would read a trailing newline as one more node
    assert len(lines) == len(voc.parent)  # the root is implicit
    fields = lines[1].split()
    assert len(fields) == 35 and fields[0] == "0" and fields[1] in ("0", "1")
    again = load_vocabulary(path)
    assert (again.k, again.levels, again.scoring, again.weighting) == (6, 3, 0, 0)
    np.testing.assert_array_equal(again.parent, voc.parent)
    np.testing.assert_array_equal(again.is_leaf, voc.is_leaf)
    np.testing.assert_array_equal(again.descriptors, voc.descriptors)
    np.testing.assert_allclose(again.weights, voc.weights, rtol=1e-8)


def _write(tmp_path, text: str):
    path = tmp_path / "bad.txt"
    path.write_text(text)
    return path


NODE = "0 1 " + " ".join(["7"] * 32) + " 0.5"


@pytest.mark.parametrize(
    "text, message",
    [
        ("", "empty file"),
        ("10 6 0\n" + NODE, "header must be 4 integers"),
        ("30 6 0 0\n" + NODE, "out of range"),
        ("10 6 0 0\n0 1 1 2 3 0.5", r"bad.txt:2: expected 35 fields"),
        ("10 6 0 0\n" + NODE + "\n5 1 " + " ".join(["7"] * 32) + " 0.5", r":3: parent id 5 must name an earlier node"),
        ("10 6 0 0\n" + NODE + "\n1 1 " + " ".join(["7"] * 32) + " 0.5", r":3: parent 1 is a leaf"),
        ("10 6 0 0\n0 1 " + " ".join(["300"] * 32) + " 0.5", "descriptor bytes must be 0..255"),
        ("10 6 0 0\n0 1 " + " ".join(["7"] * 32) + " nan", "weight must be finite"),
        ("10 6 0 0\n0 0 " + " ".join(["7"] * 32) + " 0", "no leaf nodes"),
        ("10 6 0 0\n0 x " + " ".join(["7"] * 32) + " 0", "not an integer"),
    ],
)
def test_malformed_files_raise_naming_the_problem(tmp_path, text, message):
    with pytest.raises(VocabularyError, match=message):
        load_vocabulary(_write(tmp_path, text))


def test_unreadable_files_raise(tmp_path):
    with pytest.raises(VocabularyError, match="cannot read"):
        load_vocabulary(tmp_path / "missing.txt")
    binary = tmp_path / "voc.bin"
    binary.write_bytes(b"\xff\xfe\x00\x81" * 10)
    with pytest.raises(VocabularyError, match="not a text vocabulary"):
        load_vocabulary(binary)


def test_training_input_is_checked():
    with pytest.raises(VocabularyError, match=r"\(N, 32\) uint8"):
        train_vocabulary(np.zeros((50, 16), np.uint8), np.zeros(50))
    with pytest.raises(VocabularyError, match="image_index has 3 entries"):
        train_vocabulary(np.zeros((50, 32), np.uint8), np.zeros(3))
    with pytest.raises(VocabularyError, match="k .* within 2..20"):
        train_vocabulary(np.zeros((50, 32), np.uint8), np.zeros(50), k=40)
    with pytest.raises(VocabularyError, match="need at least k=10 descriptors"):
        train_vocabulary(np.zeros((5, 32), np.uint8), np.zeros(5))
    with pytest.raises(VocabularyError, match="no ORB features"):
        extract_orb_descriptors([np.full((100, 100), 50, np.uint8)])


def test_identical_descriptors_make_a_single_word():
    voc = train_vocabulary(np.full((40, 32), 9, np.uint8), np.arange(40) % 4, k=5, levels=3)
    assert isinstance(voc, OrbVocabulary) and voc.n_words >= 1
    assert np.all(voc.transform(np.full((3, 32), 9, np.uint8)) == voc.transform(np.full((1, 32), 9, np.uint8))[0])


def test_cli_train_vocabulary(tmp_path, images, capsys):
    from gateway.cli.vo import main

    folder = tmp_path / "imgs" / "cam0"
    folder.mkdir(parents=True)
    for i, image in enumerate(images):
        cv2.imwrite(str(folder / f"{i:03d}.png"), image)
    out = tmp_path / "voc.txt"
    assert (
        main(
            [
                "train-vocabulary",
                "--images",
                str(tmp_path / "imgs"),
                "--out",
                str(out),
                "--k",
                "5",
                "--levels",
                "3",
                "--max-images",
                "6",
                "--features",
                "200",
            ]
        )
        == 0
    )
    assert "6 images" in capsys.readouterr().err
    voc = load_vocabulary(out)
    assert (voc.k, voc.levels) == (5, 3) and voc.n_words > 25
    assert main(["train-vocabulary", "--images", str(tmp_path / "nothing"), "--out", str(out)]) == 2
    assert "no such folder" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["train-vocabulary", "--images", str(tmp_path / "empty"), "--out", str(out)]) == 2
    assert "no images" in capsys.readouterr().err
    assert main(["train-vocabulary", "--images", str(tmp_path / "imgs"), "--out", str(out), "--k", "50"]) == 2
    assert "within 2..20" in capsys.readouterr().err


def test_fast_file_check_names_the_line_orbslam3_would_hang_on(trained, tmp_path):
    from drivers.orb_vocabulary import check_vocabulary_file

    _desc, _index, voc = trained
    good = tmp_path / "voc.txt"
    save_vocabulary(voc, good)
    check_vocabulary_file(good)
    # DBoW2's own writer puts two spaces before the weight and ends with a newline: accepted.
    dbow2_style = tmp_path / "dbow2.txt"
    dbow2_style.write_text("10 6 0 0\n" + NODE.replace(" 0.5", "  0.5") + "\n")
    check_vocabulary_file(dbow2_style)
    lines = good.read_text().split("\n")
    lines[5] = lines[5].replace(" ", " x", 1)
    bad = _write(tmp_path, "\n".join(lines))
    with pytest.raises(VocabularyError, match=r"bad.txt:6: not a node line"):
        check_vocabulary_file(bad)
    with pytest.raises(VocabularyError, match=r"bad.txt:1: not a DBoW2 text vocabulary"):
        check_vocabulary_file(_write(tmp_path, "hello\n" + NODE))
    with pytest.raises(VocabularyError, match="out of DBoW2's range"):
        check_vocabulary_file(_write(tmp_path, "10 12 0 0\n" + NODE))
    with pytest.raises(VocabularyError, match="no node lines"):
        check_vocabulary_file(_write(tmp_path, "10 6 0 0\n"))
