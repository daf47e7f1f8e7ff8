"""Values that enter through the command line or a sequence's lists are refused in one line before any work:
`scenes generate` sizes this machine cannot hold (nothing is created), list paths that leave the sequence."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from clitools import cli, one_line_error  # noqa: E402
from sequences import shared_data  # noqa: E402

from jlaw_gtsam.core.errors import JlawError  # noqa: E402
from jlaw_gtsam.data.sequence import load_sequence  # noqa: E402


@pytest.mark.parametrize(
    "extra, needle",
    [
        (["--frames", str(10**12)], "GiB of memory needed"),
        (["--frames", str(10**8), "--size", "8"], "GiB of memory needed"),
        (["--size", "100000"], "over this GL context's limit"),
        (["--size", "9000"], "over this GL context's limit"),  # 18000 px with the default supersampling
        (["--supersample", "0"], "--supersample must be"),
    ],
)
def test_scenes_generate_refuses_sizes_before_creating_anything(tmp_path, extra, needle):
    rc, _, err = cli(["scenes", "generate", "-o", str(tmp_path / "o"), "--scenes", "1", "--quiet", *extra])
    one_line_error(rc, err, needle, command="scenes")
    assert sorted(tmp_path.iterdir()) == []


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return shared_data(tmp_path_factory)


@pytest.mark.parametrize("where", ["../../other_seq/rgb/x.png", "../s1/rgb/{name}", "/abs/{name}", "rgb/../../{name}"])
def test_list_paths_outside_the_sequence_are_refused(root, tmp_path, where):
    seq = tmp_path / "seq"
    shutil.copytree(root / "s0", seq)
    lines = (seq / "rgb.txt").read_text().splitlines()
    k = next(i for i, ln in enumerate(lines) if ln and not ln.startswith("#"))
    stamp, rel = lines[k].split()
    lines[k] = f"{stamp} {where.format(name=Path(rel).name)}"
    (seq / "rgb.txt").write_text("\n".join(lines) + "\n")
    rc, _, err = cli(["smooth", str(seq), "--checkpoint", str(root / "ckpt"), "-o", str(tmp_path / "o.h5")])
    one_line_error(rc, err, "lies outside the sequence directory", f"line {k + 1}", command="smooth")
    assert not (tmp_path / "o.h5").exists()


def test_paths_that_stay_inside_and_symlinked_image_dirs_are_read(root, tmp_path):
    seq = tmp_path / "seq"
    shutil.copytree(root / "s0", seq)
    text = (seq / "rgb.txt").read_text()
    (seq / "rgb.txt").write_text(text.replace(" rgb/", " depth/../rgb/", 1).replace(" rgb/", " ./rgb/", 1))
    s = load_sequence(seq)
    assert len(s) == 48 and s.rgb(0).shape == s.rgb(1).shape == (48, 48, 3)
    link = tmp_path / "linked"
    shutil.copytree(root / "s0", link, ignore=shutil.ignore_patterns("rgb"))
    shutil.copytree(root / "s0" / "rgb", tmp_path / "elsewhere")
    (link / "rgb").symlink_to(tmp_path / "elsewhere")  # a symlinked image directory is the user's choice
    assert len(load_sequence(link)) == 48
    (seq / "rgb.txt").write_text(text.replace(" rgb/", " ../seq/rgb/", 1))  # back in through the parent: refused
    with pytest.raises(JlawError, match="outside"):
        load_sequence(seq)


def test_scenes_generate_never_writes_over_a_foreign_index_or_into_a_sequence(root, tmp_path):
    d = tmp_path / "mine"
    d.mkdir()
    (d / "index.json").write_text('{"mine": 1}\n')
    small = ["--frames", "4", "--size", "16", "--scenes", "1", "--quiet"]
    rc, _, err = cli(["scenes", "generate", "-o", str(d), *small])
    one_line_error(rc, err, "not written by jlaw scenes generate", command="scenes")
    assert sorted(p.name for p in d.iterdir()) == ["index.json"] and (d / "index.json").read_text() == '{"mine": 1}\n'
    seq = tmp_path / "seq"
    shutil.copytree(root / "s0", seq)
    before = sorted(p.name for p in seq.iterdir())
    rc, _, err = cli(["scenes", "generate", "-o", str(seq), *small])
    one_line_error(rc, err, "is a sequence directory", command="scenes")
    assert sorted(p.name for p in seq.iterdir()) == before
