"""PT label files (restricted unpickling behind a trust flag), our npz/json format, query selection."""
import collections
import os
import pickle

import numpy as np
import pytest

from prefmmt_jax.data.labels import (PreferenceLabels, load_labels, load_pt_labels, save_labels,
                                     select_queries, write_pt_labels)
from prefmmt_jax.errors import PrefMMTInputError

# task: (#labels, #index entries, (-1, 0, 1) counts, index dtype) from the labels' README table
PT_TASKS = {
    "hopper-medium-replay-v2": (500, 500, (191, 121, 188), np.int32),
    "hopper-medium-expert-v2": (100, 500, (28, 32, 40), np.int32),
    "walker2d-medium-replay-v2": (500, 500, (117, 164, 219), np.int32),
    "walker2d-medium-expert-v2": (100, 500, (24, 30, 46), np.int32),
    "antmaze-medium-play-v2": (1000, 1000, (488, 243, 269), np.int32),
    "antmaze-medium-diverse-v2": (1000, 1000, (288, 342, 370), np.int32),
    "antmaze-large-play-v2": (1000, 1000, (637, 200, 163), np.int64),
    "antmaze-large-diverse-v2": (1000, 1000, (266, 358, 376), np.int32),
}


@pytest.mark.parametrize("task", sorted(PT_TASKS))
def test_pt_human_labels_all_d4rl_tasks(pt_labels_dir, task):
    n_labels, n_index, (ties, first, second), dtype = PT_TASKS[task]
    folder = pt_labels_dir / task
    labels = load_pt_labels(folder, trust_pickle=True)
    assert len(labels) == n_labels and labels.query_len == 100
    assert labels.metadata["n_index_entries"] == n_index
    assert labels.metadata["index_dtype"] == np.dtype(dtype).name
    assert labels.indices_1.dtype == np.int64 and labels.labels.dtype == np.float32
    counts = collections.Counter(labels.raw.tolist())
    assert (counts[-1], counts[0], counts[1]) == (ties, first, second)
    # targets: 0 -> [1,0], 1 -> [0,1], -1 -> [0.5,0.5]
    np.testing.assert_array_equal(labels.labels[labels.raw == 0], [[1, 0]] * first)
    np.testing.assert_array_equal(labels.labels[labels.raw == 1], [[0, 1]] * second)
    np.testing.assert_array_equal(labels.labels[labels.raw == -1], [[0.5, 0.5]] * ties)
    # label i belongs to the FIRST len(labels) index entries, in PT's sorted-listdir order
    names = sorted(os.listdir(folder))
    with open(folder / names[1], "rb") as f:
        idx1 = pickle.load(f)  # the test trusts PT's real files
    with open(folder / names[0], "rb") as f:
        idx2 = pickle.load(f)
    assert idx1.dtype == dtype and len(idx1) == n_index
    np.testing.assert_array_equal(labels.indices_1, idx1[:n_labels])
    np.testing.assert_array_equal(labels.indices_2, idx2[:n_labels])
    assert np.all(labels.indices_1 != labels.indices_2)  # README: no self-comparisons


def test_robosuite_query_len_from_file_name(pt_labels_dir):
    labels = load_pt_labels(pt_labels_dir / "Lift_ph", trust_pickle=True)
    assert labels.query_len == 50
    with pytest.raises(PrefMMTInputError, match="query_len 100 contradicts"):
        load_pt_labels(pt_labels_dir / "Lift_ph", trust_pickle=True, query_len=100)


def make_labels(n=12, seed=0, query_len=7, big=False):
    rng = np.random.default_rng(seed)
    top = 2**33 if big else 1000
    return PreferenceLabels.from_raw(rng.integers(0, top, n), rng.integers(0, top, n),
                                     rng.choice([0, 1, -1], n), query_len,
                                     {"synthetic": True, "teacher": "scripted", "seed": seed})


def test_refuses_without_trust_flag(tmp_path):
    write_pt_labels(tmp_path / "task", make_labels())
    with pytest.raises(PrefMMTInputError, match="trust_pickle=True.*arbitrary code|arbitrary code.*trust_pickle=True"):
        load_pt_labels(tmp_path / "task")


class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


class _EvalEvil:
    def __reduce__(self):
        return eval, ("__import__('os').getcwd()",)


@pytest.mark.parametrize("payload_kind, which", [("system", "label_human"), ("system", "indices_num12"),
                                                  ("eval", "indices_2_num12")])
def test_malicious_pickle_rejected(tmp_path, payload_kind, which):
    folder = tmp_path / "task"
    write_pt_labels(folder, make_labels())
    marker = tmp_path / "pwned"
    evil = _Evil(marker) if payload_kind == "system" else _EvalEvil()
    with open(folder / which, "wb") as f:
        pickle.dump(evil, f, protocol=4)
    pattern = r"(posix|os|nt)\.system" if payload_kind == "system" else r"builtins\.eval"
    with pytest.raises(PrefMMTInputError, match=f"{which}.*{pattern}.*refusing"):
        load_pt_labels(folder, trust_pickle=True)
    assert not marker.exists()


def test_pt_writer_loader_round_trip(tmp_path):
    labels = make_labels(n=15)
    paths = write_pt_labels(tmp_path / "hopper-x", labels)
    assert sorted(os.listdir(tmp_path / "hopper-x")) == ["indices_2_num15", "indices_num15", "label_human"]
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]
    back = load_pt_labels(tmp_path / "hopper-x", trust_pickle=True, query_len=7)
    np.testing.assert_array_equal(back.indices_1, labels.indices_1)
    np.testing.assert_array_equal(back.indices_2, labels.indices_2)
    np.testing.assert_array_equal(back.labels, labels.labels)
    raw_bytes = open(paths["indices_num15"], "rb").read()
    assert raw_bytes[:2] == b"\x80\x04" and b"numpy.core.multiarray" in raw_bytes  # PT-era numpy name
    with open(paths["indices_num15"], "rb") as f:
        assert pickle.load(f).dtype == np.int32
    with open(paths["label_human"], "rb") as f:
        lab = pickle.load(f)
    assert type(lab) is list and all(type(v) is int for v in lab) and lab == labels.raw.tolist()
    # rewriting replaces the trio; values that need int64 are written as int64
    big = make_labels(n=4, big=True)
    write_pt_labels(tmp_path / "hopper-x", big)
    assert sorted(os.listdir(tmp_path / "hopper-x")) == ["indices_2_num4", "indices_num4", "label_human"]
    back = load_pt_labels(tmp_path / "hopper-x", trust_pickle=True)
    assert back.metadata["index_dtype"] == "int64"
    np.testing.assert_array_equal(back.indices_1, big.indices_1)


def test_pt_writer_rejects_soft_labels_and_foreign_folders(tmp_path):
    soft = PreferenceLabels(np.arange(2), np.arange(2) + 5, [[0.7, 0.3], [1, 0]], 5)
    with pytest.raises(PrefMMTInputError, match="soft label \\[0.7"):
        write_pt_labels(tmp_path / "a", soft)
    assert not (tmp_path / "a").exists()
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "notes.txt").write_text("mine")
    with pytest.raises(PrefMMTInputError, match="other files \\['notes.txt'\\]"):
        write_pt_labels(tmp_path / "b", make_labels())
    assert (tmp_path / "b" / "notes.txt").read_text() == "mine"


def test_pt_loader_rejects_bad_folders(tmp_path):
    folder = tmp_path / "task"
    write_pt_labels(folder, make_labels())
    (folder / "label_dummy").write_bytes(pickle.dumps([1]))
    with pytest.raises(PrefMMTInputError, match="has 4 entries.*exactly those three files"):
        load_pt_labels(folder, trust_pickle=True)
    os.remove(folder / "label_dummy")
    with open(folder / "label_human", "wb") as f:
        pickle.dump([0, 1, 2] + [0] * 9, f, protocol=4)
    with pytest.raises(PrefMMTInputError, match="label_human.*label 2 at position 2.*\\{0, 1, -1\\}"):
        load_pt_labels(folder, trust_pickle=True)
    with open(folder / "label_human", "wb") as f:  # more labels than index entries
        pickle.dump([0] * 13, f, protocol=4)
    with pytest.raises(PrefMMTInputError, match="indices_num12.*12 index entries but.*13 labels"):
        load_pt_labels(folder, trust_pickle=True)
    with open(folder / "label_human", "wb") as f:  # fewer labels: only the first 5 pairs count
        pickle.dump([1] * 5, f, protocol=4)
    five = load_pt_labels(folder, trust_pickle=True)
    np.testing.assert_array_equal(five.indices_1, make_labels().indices_1[:5])
    (folder / "label_human").write_bytes(b"\x80\x04garbage")
    with pytest.raises(PrefMMTInputError, match="label_human.*cannot unpickle"):
        load_pt_labels(folder, trust_pickle=True)
    with pytest.raises(PrefMMTInputError, match="not a folder"):
        load_pt_labels(tmp_path / "nope", trust_pickle=True)


@pytest.mark.parametrize("suffix", [".npz", ".json"])
def test_safe_format_round_trip(tmp_path, suffix):
    labels = PreferenceLabels(np.array([3, 10, 20]), np.array([50, 60, 70]),
                              np.array([[1, 0], [0.25, 0.75], [0.5, 0.5]], np.float32), 25,
                              {"synthetic": True, "teacher": "bt_stochastic", "seed": 4, "beta": 1.5})
    path = tmp_path / f"labels{suffix}"
    save_labels(path, labels)
    back = load_labels(path)
    np.testing.assert_array_equal(back.indices_1, labels.indices_1)
    np.testing.assert_array_equal(back.indices_2, labels.indices_2)
    np.testing.assert_array_equal(back.labels, labels.labels)
    assert back.labels.dtype == np.float32 and back.indices_1.dtype == np.int64
    assert back.query_len == 25
    assert {k: v for k, v in back.metadata.items() if k != "path"} == labels.metadata
    assert back.raw.tolist() == [0, 1, -1]
    if suffix == ".npz":
        with np.load(path, allow_pickle=False) as z:  # nothing pickled inside
            assert set(z.files) == {"indices_1", "indices_2", "labels", "header_json"}


def test_safe_format_rejects_bad_files(tmp_path):
    with pytest.raises(PrefMMTInputError, match="unknown extension.*.npz or .json"):
        save_labels(tmp_path / "x.pkl", make_labels())
    (tmp_path / "bad.json").write_text('{"format": "other", "query_len": 3, "indices_1": [], '
                                       '"indices_2": [], "labels": []}')
    with pytest.raises(PrefMMTInputError, match="bad.json.*field 'format'"):
        load_labels(tmp_path / "bad.json")
    (tmp_path / "trunc.npz").write_bytes(b"PK\x03\x04broken")
    with pytest.raises(PrefMMTInputError, match="trunc.npz.*cannot read labels"):
        load_labels(tmp_path / "trunc.npz")


def test_preference_labels_validation():
    with pytest.raises(PrefMMTInputError, match="3 labels but 2 / 3 index entries"):
        PreferenceLabels(np.arange(2), np.arange(3), np.full((3, 2), 0.5), 5)
    with pytest.raises(PrefMMTInputError, match="field 'labels'.*summing to 1"):
        PreferenceLabels(np.arange(2), np.arange(2), [[1, 1], [0, 1]], 5)
    with pytest.raises(PrefMMTInputError, match="negative start index -1"):
        PreferenceLabels(np.array([-1, 2]), np.arange(2), [[1, 0], [0, 1]], 5)
    with pytest.raises(PrefMMTInputError, match="label 3 at position 1"):
        PreferenceLabels.from_raw([0, 1], [2, 3], [0, 3], 5)


def test_select_last_k_is_pts_rule(pt_labels_dir):
    labels = load_pt_labels(pt_labels_dir / "hopper-medium-replay-v2", trust_pickle=True)
    train, heldout = select_queries(labels, 100, rule="last_k")
    # PT: query_range = arange(len - K, len); eval: the last int(0.1 K) labels
    np.testing.assert_array_equal(train.indices_1, labels.indices_1[400:500])
    np.testing.assert_array_equal(train.labels, labels.labels[400:500])
    np.testing.assert_array_equal(heldout.indices_2, labels.indices_2[490:500])
    assert set(heldout.indices_1.tolist()) <= set(train.indices_1.tolist())  # PT's overlap


def _pairs(labels):
    return set(zip(labels.indices_1.tolist(), labels.indices_2.tolist()))


def test_select_split_disjoint_and_deterministic():
    labels = make_labels(n=200, seed=1)
    train, heldout = select_queries(labels, 150, rule="split", heldout_fraction=0.1, seed=3)
    assert len(train) == 135 and len(heldout) == 15
    assert not _pairs(train) & _pairs(heldout)
    pool = PreferenceLabels(labels.indices_1[50:], labels.indices_2[50:], labels.labels[50:], 7)
    assert _pairs(train) | _pairs(heldout) == _pairs(pool)  # drawn from the last 150 like PT
    again = select_queries(labels, 150, seed=3)
    np.testing.assert_array_equal(again[0].indices_1, train.indices_1)
    np.testing.assert_array_equal(again[1].indices_1, heldout.indices_1)
    other = select_queries(labels, 150, seed=4)
    assert _pairs(other[1]) != _pairs(heldout)
    assert train.metadata["part"] == "train" and heldout.metadata["selection_rule"] == "split"
    with pytest.raises(PrefMMTInputError, match="num_query 201 with 200 labels"):
        select_queries(labels, 201)
    with pytest.raises(PrefMMTInputError, match="unknown rule"):
        select_queries(labels, 10, rule="first_k")


# --------------------------------------------------------------------------- prefmmt_jax.labels_fetch

def _build_pt_tarball(tmp_path, break_task=False):
    """A small tarball with PT's repository layout plus junk and hostile members."""
    import io
    import tarfile
    src = tmp_path / "src"
    write_pt_labels(src / "hopper-x", make_labels(n=6))
    write_pt_labels(src / "antmaze-y", make_labels(n=4, seed=2))
    tar_path = tmp_path / "PreferenceTransformer-abc.tar.gz"
    top = "PreferenceTransformer-abc"
    with tarfile.open(tar_path, "w:gz") as tar:
        for task in ("hopper-x", "antmaze-y"):
            for name in sorted(os.listdir(src / task)):
                if break_task and task == "antmaze-y" and name == "label_human":
                    continue
                tar.add(src / task / name, arcname=f"{top}/human_label/{task}/{name}")
        def add_bytes(name, payload, kind=tarfile.REGTYPE, link=""):
            info = tarfile.TarInfo(name)
            info.size, info.type, info.linkname = len(payload), kind, link
            tar.addfile(info, io.BytesIO(payload) if kind == tarfile.REGTYPE else None)
        add_bytes(f"{top}/README.md", b"readme")
        add_bytes(f"{top}/human_label/label_program.ipynb", b"{}")
        add_bytes(f"{top}/human_label/hopper-x/label_dummy", pickle.dumps([1]))
        add_bytes(f"{top}/human_label/../../evil_dotdot", b"x")
        add_bytes("/tmp/evil_absolute_prefmmt", b"x")
        add_bytes(f"{top}/human_label/antmaze-y/link", b"", tarfile.SYMTYPE, "/etc/passwd")
    return tar_path


def test_fetch_from_local_tarball(tmp_path):
    from prefmmt_jax import labels_fetch as fetch
    tar_path = _build_pt_tarball(tmp_path)
    out = tmp_path / "out"
    assert fetch.main(["--url", tar_path.as_uri(), "--out", str(out)]) == 0
    assert sorted(os.listdir(out)) == ["FETCHED.json", "antmaze-y", "hopper-x"]
    assert sorted(os.listdir(out / "hopper-x")) == ["indices_2_num6", "indices_num6", "label_human"]
    back = load_pt_labels(out / "hopper-x", trust_pickle=True)
    np.testing.assert_array_equal(back.labels, make_labels(n=6).labels)
    assert not (tmp_path / "evil_dotdot").exists() and not os.path.exists("/tmp/evil_absolute_prefmmt")
    import json
    summary = json.loads((out / "FETCHED.json").read_text())
    assert summary["tasks"] == {"antmaze-y": 4, "hopper-x": 6}
    assert any("unsafe path" in s for s in summary["skipped"])
    assert any("link" in s and "regular file" in s for s in summary["skipped"])
    # only one task, re-fetched over an existing copy
    assert fetch.main(["--url", tar_path.as_uri(), "--out", str(out), "--tasks", "hopper-x"]) == 0
    assert not [p for p in os.listdir(out) if p.startswith(".")]


def test_fetch_errors_are_clear(tmp_path, capsys):
    from prefmmt_jax import labels_fetch as fetch
    broken = _build_pt_tarball(tmp_path, break_task=True)
    out = tmp_path / "out"
    assert fetch.main(["--url", broken.as_uri(), "--out", str(out)]) == 2
    assert "task antmaze-y: expected exactly" in capsys.readouterr().err
    assert [p for p in os.listdir(out)] == []  # nothing half-installed
    assert fetch.main(["--url", (tmp_path / "missing.tar.gz").as_uri(), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "cannot download" in err and "--url file://" in err
    assert fetch.main(["--url", "http://127.0.0.1:9/x.tar.gz", "--out", str(out), "--timeout", "2"]) == 2
    assert "No network?" in capsys.readouterr().err
    (tmp_path / "notatar.tar.gz").write_bytes(b"plain text")
    assert fetch.main(["--url", (tmp_path / "notatar.tar.gz").as_uri(), "--out", str(out)]) == 2
    assert "not a readable tar archive" in capsys.readouterr().err
