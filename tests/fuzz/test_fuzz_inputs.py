"""Fuzz: generated bad datasets of every format, bad options, bad command lines and file systems.

Each case starts from a small valid dataset (checked to run), breaks one thing in it — a field's
type, value, shape or finiteness, a file's bytes — and runs `econsg run` in-process. Asserted: exit
1 for data and file-system problems, 2 for usage; one `error:` line naming what is wrong; no
traceback (no exception escapes the CLI); no artifact and no `latest` pointer in the cache.
The mutations are drawn with a fixed seed, so a failure reproduces.
"""

from __future__ import annotations

import copy
import json
import random
import subprocess
import sys
import textwrap
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from pipeline.cli import app

ROOT = Path(__file__).resolve().parents[2]
runner = CliRunner()
H, W, N = 12, 16, 3
SEED = 15
CASES_PER_FORMAT = {"transforms": 70, "colmap": 45, "replica": 45, "scannet": 45, "synthetic": 20}


# valid datasets ---------------------------------------------------------------------------------
def png(img: np.ndarray, ext: str = ".png") -> bytes:
    ok, buf = cv2.imencode(ext, img)
    assert ok
    return buf.tobytes()


def colour(i: int, h: int = H, w: int = W) -> bytes:
    return png(np.random.default_rng(i).integers(0, 255, (h, w, 3), dtype=np.uint8))


def orbit(n: int = N) -> list[np.ndarray]:
    """OpenCV camera-to-world matrices on a circle, looking at the origin."""
    out = []
    for i in range(n):
        a = 2 * np.pi * i / n
        eye = np.array([3 * np.cos(a), 3 * np.sin(a), 1.0])
        fwd = -eye / np.linalg.norm(eye)
        right = np.cross(fwd, [0, 0, 1.0])
        right /= np.linalg.norm(right)
        m = np.eye(4)
        m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = right, np.cross(fwd, right), fwd, eye
        out.append(m)
    return out


def gl(c2w: np.ndarray) -> list:
    m = c2w.copy()
    m[:3, 1:3] *= -1
    return m.tolist()


def transforms_base() -> dict:
    meta = {"fl_x": 20.0, "fl_y": 20.0, "cx": 8.0, "cy": 6.0, "w": W, "h": H, "depth_scale": 0.001,
            "semantic_classes": ["none", "wall", "floor"], "semantic_ignore_index": 0,
            "frames": [{"file_path": f"images/f{i}.png", "transform_matrix": gl(m),
                        "depth_file_path": f"depth/f{i}.png", "semantic_file_path": f"sem/f{i}.png"}
                       for i, m in enumerate(orbit())]}
    files = {"transforms.json": meta}
    for i in range(N):
        files[f"images/f{i}.png"] = colour(i)
        files[f"depth/f{i}.png"] = png(np.full((H, W), 2000, np.uint16))
        files[f"sem/f{i}.png"] = png(np.full((H, W), 1 + i % 2, np.uint8))
    return files


def colmap_base() -> dict:
    from scipy.spatial.transform import Rotation

    files = {"sparse/0/cameras.txt": f"1 PINHOLE {W} {H} 20 22 8 6\n", "sparse/0/points3D.txt": ""}
    lines = []
    for i, c2w in enumerate(orbit()):
        w2c = np.linalg.inv(c2w)
        qx, qy, qz, qw = Rotation.from_matrix(w2c[:3, :3]).as_quat()
        t = w2c[:3, 3]
        lines += [f"{i + 1} {qw} {qx} {qy} {qz} {t[0]} {t[1]} {t[2]} 1 img{i}.png", ""]
        files[f"images/img{i}.png"] = colour(i)
    files["sparse/0/images.txt"] = "\n".join(lines) + "\n"
    return files


def replica_base() -> dict:
    files = {"cam_params.json": {"camera": {"w": W, "h": H, "fx": 20.0, "fy": 20.0, "cx": 7.5, "cy": 5.5,
                                            "scale": 6553.5}},
             "traj.txt": "".join(" ".join(str(float(v)) for v in m.ravel()) + "\n" for m in orbit()),
             "info_semantic.json": {"classes": [{"id": 1, "name": "wall"}, {"id": 2, "name": "floor"}]}}
    for i in range(N):
        files[f"results/frame{i:06d}.jpg"] = png(np.random.default_rng(i).integers(0, 255, (H, W, 3), dtype=np.uint8), ".jpg")
        files[f"results/depth{i:06d}.png"] = png(np.full((H, W), 9000, np.uint16))
        files[f"semantic_class/semantic_class_{i}.png"] = png(np.full((H, W), 1 + i % 2, np.uint8))
    return files


def scannet_base() -> dict:
    files = {"intrinsic/intrinsic_color.txt": "20 0 8 0\n0 20 6 0\n0 0 1 0\n0 0 0 1\n",
             "scannetv2-labels.combined.tsv": "id\traw_category\tnyu40id\tnyu40class\n1\twall\t1\twall\n2\tfloor\t2\tfloor\n"}
    for i, m in enumerate(orbit()):
        files[f"color/{i}.jpg"] = png(np.random.default_rng(i).integers(0, 255, (H, W, 3), dtype=np.uint8), ".jpg")
        files[f"depth/{i}.png"] = png(np.full((H // 2, W // 2), 2000, np.uint16))
        files[f"pose/{i}.txt"] = "\n".join(" ".join(str(float(v)) for v in row) for row in m) + "\n"
        files[f"label-filt/{i}.png"] = png(np.full((H, W), 1 + i % 2, np.uint8))
    return files


BASES = {"transforms": transforms_base, "colmap": colmap_base, "replica": replica_base, "scannet": scannet_base}


# mutations --------------------------------------------------------------------------------------
NAN, INF = float("nan"), float("inf")
NOT_A_NUMBER = ["abc", [], {}, True, None, NAN, INF, -INF, [1, 2]]
NOT_POSITIVE = [0, -1, -20.5, 0.0]
NOT_A_SIZE = [0, -3, 13.5, "14", True, NAN, 10 ** 12 + 1]
GARBAGE = [b"", b"\x00" * 7, b"not an image at all", b"\xff\xd8\xff\xe0 truncated jpeg", bytes(range(256)) * 3]
NON_RIGID = [np.diag([2.0, 1, 1, 1]), np.diag([1.0, 1, -1, 1]), np.array([[1, 0.5, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]),
             np.array([[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0.3, 0, 1]]), np.zeros((4, 4))]


def bad_matrix(rng: random.Random, shape=(4, 4)):
    kind = rng.randrange(7)
    if kind == 0:
        return "identity"
    if kind == 1:
        return np.eye(3).tolist()
    if kind == 2:
        return [[1, 0, 0, 0], [0, 1, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
    if kind == 3:
        m = np.eye(4).tolist()
        m[rng.randrange(3)][rng.randrange(4)] = rng.choice([NAN, INF, -INF])
        return m
    if kind == 4:
        m = np.eye(4).tolist()
        m[1][1] = "one"
        return m
    if kind == 5:
        return rng.choice(NON_RIGID).tolist()
    return rng.choice([None, 7, {}])


def mut_transforms(files: dict, rng: random.Random) -> str:
    meta = files["transforms.json"]
    frames = meta["frames"]
    i = rng.randrange(len(frames))
    kind = rng.randrange(16)
    if kind == 0:
        files["transforms.json"] = rng.choice([[], "frames", 3, None, [meta]])
        return "top level not an object"
    if kind == 1:
        files["transforms.json"] = rng.choice([b'{"frames": [', b"\xff\xfe{}", b"{'single': 'quotes'}", b"", b"[" * 5000])
        return "not JSON"
    if kind == 2:
        meta["frames"] = rng.choice([[], {}, "frames", None, 5])
        return "frames not a list"
    if kind == 3:
        frames[i] = rng.choice([5, "x", [], None])
        return "frame not an object"
    if kind == 4:
        del frames[i][rng.choice(["file_path", "transform_matrix"])]
        return "frame key missing"
    if kind == 5:
        frames[i][rng.choice(["file_path", "depth_file_path", "semantic_file_path"])] = rng.choice([3, None, "", [], {"a": 1}, "bad\x00name"])
        return "path not a string"
    if kind == 6:
        frames[i]["transform_matrix"] = bad_matrix(rng)
        return "bad pose"
    if kind == 7:
        key = rng.choice(["fl_x", "fl_y"])
        (frames[i] if rng.random() < 0.5 else meta)[key] = rng.choice(NOT_POSITIVE + NOT_A_NUMBER[:4] + [NAN, INF])
        return f"bad {key}"
    if kind == 8:
        meta[rng.choice(["cx", "cy", "k1", "k2", "p1"])] = rng.choice(["abc", [], {}, True, NAN, INF])
        return "bad principal point / distortion"
    if kind == 9:
        meta[rng.choice(["w", "h"])] = rng.choice(NOT_A_SIZE)
        return "bad image size"
    if kind == 10:
        del meta["fl_x"], meta["fl_y"]
        meta[rng.choice(["camera_angle_x", "camera_angle_y"])] = rng.choice([0, -1.0, 3.2, 4.0, "wide", NAN, INF, []])
        if "camera_angle_x" not in meta:
            meta["camera_angle_x"] = 0.8
        return "bad field of view"
    if kind == 11:
        meta["depth_scale"] = rng.choice(NOT_POSITIVE + ["x", NAN, INF, [], True])
        return "bad depth_scale"
    if kind == 12:
        choice = rng.randrange(4)
        if choice == 0:
            meta["semantic_classes"] = rng.choice(["abc", [], {}, None, [1, 2, 3], ["a", None]])
        elif choice == 1:
            meta["semantic_ignore_index"] = rng.choice(["0", 0.5, [], {}])
        elif choice == 2:
            del frames[i]["semantic_file_path"]
        else:
            files[f"sem/f{i}.png"] = png(np.full((H, W), 9, np.uint8))
        return "bad semantics"
    if kind == 13:
        meta["camera_model"] = rng.choice(["OPENCV_FISHEYE", 3, [], None, "EQUIRECTANGULAR"])
        return "bad camera model"
    if kind == 14:
        target = rng.choice([f"images/f{i}.png", f"depth/f{i}.png", f"sem/f{i}.png"])
        files[target] = rng.choice(GARBAGE + [colour(i, H + 2, W)])
        return f"bad file {target}"
    for k in range(N):
        del files[f"images/f{k}.png"]
    return "no image exists"


def mut_colmap(files: dict, rng: random.Random) -> str:
    kind = rng.randrange(11)
    i = rng.randrange(N)
    if kind == 0:
        params = rng.choice(["20 22 8", "20 22 8 6 1", "0 22 8 6", "-20 22 8 6", "nan 22 8 6", "inf 22 8 6",
                             "20 abc 8 6", "20 0 8 6"])
        files["sparse/0/cameras.txt"] = f"1 PINHOLE {W} {H} {params}\n"
        return "bad camera params"
    if kind == 1:
        files["sparse/0/cameras.txt"] = rng.choice([f"1 FOO {W} {H} 20 22 8 6\n", f"1 OPENCV_FISHEYE {W} {H} 20 22 8 6 0 0 0 0\n",
                                                    f"1 PINHOLE 0 {H} 20 22 8 6\n", f"1 PINHOLE -5 {H} 20 22 8 6\n",
                                                    f"1 PINHOLE x {H} 20 22 8 6\n", f"1 PINHOLE {W + 4} {H} 20 22 8 6\n",
                                                    "garbage\n", b"\xff\xfe\x00bad"])
        return "bad camera line"
    lines = files["sparse/0/images.txt"].splitlines()
    if kind == 2:
        f = lines[2 * i].split()
        j = rng.randrange(1, 8)
        f[j] = rng.choice(["nan", "inf", "abc", "1e999"])
        lines[2 * i] = " ".join(f)
        files["sparse/0/images.txt"] = "\n".join(lines) + "\n"
        return "bad pose value"
    if kind == 3:
        f = lines[2 * i].split()
        f[1:5] = ["0", "0", "0", "0"]
        lines[2 * i] = " ".join(f)
        files["sparse/0/images.txt"] = "\n".join(lines) + "\n"
        return "zero quaternion"
    if kind == 4:
        f = lines[2 * i].split()
        f[8] = rng.choice(["7", "0", "-1", "x"])
        lines[2 * i] = " ".join(f)
        files["sparse/0/images.txt"] = "\n".join(lines) + "\n"
        return "unknown camera id"
    if kind == 5:
        lines[2 * i] = " ".join(lines[2 * i].split()[: rng.randrange(1, 9)])
        files["sparse/0/images.txt"] = "\n".join(lines) + "\n"
        return "short image line"
    if kind == 6:
        files["sparse/0/images.txt"] = rng.choice(["", "# nothing\n", b"\xff\xfe\x00\x01", "1 2 3\n"])
        return "empty or garbage images.txt"
    if kind == 7:
        del files[rng.choice(["sparse/0/cameras.txt", "sparse/0/images.txt", "sparse/0/points3D.txt"])]
        return "model file missing"
    if kind == 8:
        for k in list(files):
            if k.startswith("sparse/0/"):
                files[k.replace(".txt", ".bin")] = rng.choice(GARBAGE[1:])
                del files[k]
        return "garbage binary model"
    if kind == 9:
        files[f"images/img{i}.png"] = rng.choice(GARBAGE + [colour(i, H + 2, W)])
        return "bad image"
    for k in list(files):
        if k.startswith("images/"):
            del files[k]
    return "no images folder"


def mut_replica(files: dict, rng: random.Random) -> str:
    kind = rng.randrange(10)
    i = rng.randrange(N)
    cam = files["cam_params.json"]["camera"]
    if kind == 0:
        files["cam_params.json"] = rng.choice([b"{not json", [], "camera", {"camera": "x"}, {"camera": [1, 2]},
                                               b"\xff\xfe", {"camera": {"fx": 20}}])
        return "bad cam_params.json"
    if kind == 1:
        cam[rng.choice(["fx", "fy"])] = rng.choice(NOT_POSITIVE + NOT_A_NUMBER)
        return "bad focal length"
    if kind == 2:
        cam[rng.choice(["cx", "cy"])] = rng.choice(NOT_A_NUMBER)
        return "bad principal point"
    if kind == 3:
        cam[rng.choice(["w", "h"])] = rng.choice(NOT_A_SIZE + [W + H])
        return "bad image size"
    if kind == 4:
        cam["scale"] = rng.choice(NOT_POSITIVE + NOT_A_NUMBER)
        return "bad depth scale"
    if kind == 5:
        lines = files["traj.txt"].splitlines()
        f = lines[i].split()
        choice = rng.randrange(5)
        if choice == 0:
            lines[i] = " ".join(f[:15])
        elif choice == 1:
            f[rng.randrange(16)] = rng.choice(["nan", "inf", "x", "1e999"])
            lines[i] = " ".join(f)
        elif choice == 2:
            lines[i] = " ".join(str(float(v)) for v in rng.choice(NON_RIGID).ravel())
        elif choice == 3:
            lines = lines[:-1]
        else:
            files["traj.txt"] = rng.choice([b"\xff\xfe\x00", b""])
            return "traj not text"
        files["traj.txt"] = "\n".join(lines) + "\n"
        return "bad traj.txt"
    if kind == 6:
        files["info_semantic.json"] = rng.choice([b"{", [], {"classes": "x"}, {"classes": [5]},
                                                  {"classes": [{"id": "a", "name": "x"}]}, {"classes": [{"name": "x"}]},
                                                  {"classes": [{"id": 1, "name": 3}]}, {"classes": []},
                                                  {"classes": [{"id": 1, "name": "a"}, {"id": 1, "name": "b"}]},
                                                  {"classes": [{"id": 1.5, "name": "a"}]}])
        return "bad info_semantic.json"
    if kind == 7:
        del files[rng.choice(["info_semantic.json", "cam_params.json", "traj.txt"])]
        return "file missing"
    if kind == 8:
        target = rng.choice([f"results/frame{i:06d}.jpg", f"results/depth{i:06d}.png", f"semantic_class/semantic_class_{i}.png"])
        files[target] = rng.choice(GARBAGE)
        return f"bad file {target}"
    files[f"results/frame{i:06d}.jpg"] = png(np.zeros((H + 4, W, 3), np.uint8), ".jpg")
    return "image of another size"


def mut_scannet(files: dict, rng: random.Random) -> str:
    kind = rng.randrange(8)
    i = rng.randrange(N)
    if kind == 0:
        files["intrinsic/intrinsic_color.txt"] = rng.choice([
            "abc\n", "20 0 8\n0 20 6\n0 0 1\n", "20 0 8 0\n0 20 6\n", "0 0 8 0\n0 20 6 0\n0 0 1 0\n0 0 0 1\n",
            "-20 0 8 0\n0 20 6 0\n0 0 1 0\n0 0 0 1\n", "nan 0 8 0\n0 20 6 0\n0 0 1 0\n0 0 0 1\n",
            "20 0 inf 0\n0 20 6 0\n0 0 1 0\n0 0 0 1\n", b"\xff\xfe\x00", ""])
        return "bad intrinsics"
    if kind == 1:
        m = bad_matrix(rng)
        if isinstance(m, list) and all(isinstance(r, list) for r in m):
            files[f"pose/{i}.txt"] = "\n".join(" ".join(str(v) for v in row) for row in m) + "\n"
        else:
            files[f"pose/{i}.txt"] = str(m) + "\n"
        if "nan" in files[f"pose/{i}.txt"] or "inf" in files[f"pose/{i}.txt"]:
            for k in range(N):  # a non-finite pose is a lost frame (skipped); all lost is an error
                files[f"pose/{k}.txt"] = "-inf -inf -inf -inf\n" * 4
        return "bad pose"
    if kind == 2:
        files[f"pose/{i}.txt"] = rng.choice([b"\xff\xfe\x00", b""])
        return "pose not text"
    if kind == 3:
        del files[rng.choice([f"pose/{i}.txt", f"depth/{i}.png", f"label-filt/{i}.png", "intrinsic/intrinsic_color.txt",
                              "scannetv2-labels.combined.tsv"])]
        return "file missing"
    if kind == 4:
        src = rng.choice(["pose", "depth"])
        ext = ".txt" if src == "pose" else ".png"
        files[f"{src}/{i + 10}{ext}"] = files.pop(f"{src}/{i}{ext}")
        return "frame numbers differ"
    if kind == 5:
        files["scannetv2-labels.combined.tsv"] = rng.choice([
            "id\tnyu40id\nx\t1\n", "name\tclass\nwall\t1\n", "id\tnyu40id\n1\n", b"\xff\xfe\x00\x01", "id\tnyu40id\n1\t2.5\n"])
        return "bad label map"
    if kind == 6:
        target = rng.choice([f"color/{i}.jpg", f"depth/{i}.png", f"label-filt/{i}.png"])
        files[target] = rng.choice(GARBAGE)
        return f"bad file {target}"
    files[f"color/{i}.jpg"] = png(np.zeros((H, W + 6, 3), np.uint8), ".jpg")
    return "image of another size"


SYNTHETIC_BAD = [("width", 4), ("height", 0), ("width", -160), ("num_views", 0), ("num_views", -3), ("fov_deg", 5.0),
                 ("fov_deg", ".nan"), ("fov_deg", ".inf"), ("fov_deg", 200.0), ("fov_deg", -75.0), ("supersample", 0),
                 ("supersample", -1), ("supersample", 1000), ("seed", -1), ("downscale", 0), ("frame_stride", 0),
                 ("max_views", -1), ("test_every", -1), ("test_every", 1), ("format", "nonsense")]
MUTATORS = {"transforms": mut_transforms, "colmap": mut_colmap, "replica": mut_replica, "scannet": mut_scannet}


# running ----------------------------------------------------------------------------------------
def write_files(root: Path, files: dict) -> None:
    for rel, content in files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(content, bytes):
            p.write_bytes(content)
        elif isinstance(content, str) and not rel.endswith(".json"):
            p.write_text(content)
        else:
            p.write_text(json.dumps(content))  # NaN / Infinity come out as their non-JSON literals


@pytest.fixture
def env(tmp_path, monkeypatch):
    """The real ingest stage alone (its readers, its checks), so each case runs in milliseconds."""
    monkeypatch.setenv("ECONSG_STAGES", "tests.fuzz.fuzz_registry")
    monkeypatch.setenv("ECONSG_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("ECONSG_OUTPUTS", str(tmp_path / "outputs"))
    return tmp_path


def config(root: Path, name: str, scene: dict) -> Path:
    cfg = root / f"{name}.yaml"
    lines = [f"name: {name}", "scene:"] + [f"  {k}: {json.dumps(v) if not isinstance(v, str) or v.startswith('.') is False else v}"
                                           for k, v in scene.items()]
    cfg.write_text("\n".join(lines) + "\n")
    return cfg


def assert_clean_failure(r, codes: tuple[int, ...], cache: Path, what: str) -> None:
    out = r.output
    assert r.exit_code in codes, f"{what}: exit {r.exit_code}, expected {codes}\n{out}"
    assert isinstance(r.exception, SystemExit), f"{what}: {type(r.exception).__name__} escaped: {r.exception}\n{out}"
    assert "Traceback" not in out, f"{what}:\n{out}"
    errors = [l for l in out.splitlines() if l.startswith("error:")]
    assert len(errors) == 1 and len(errors[0]) > 20, f"{what}: expected one error line\n{out}"
    if cache.exists():
        written = [p for p in cache.rglob("*") if p.suffix == ".zarr" or p.name.startswith("latest")]
        assert not written, f"{what}: wrote {written}"


def run_case(env: Path, name: str, scene: dict) -> object:
    return runner.invoke(app, ["run", str(config(env, name, scene)), "-q"])


@pytest.mark.parametrize("fmt", list(BASES))
def test_the_valid_datasets_run(env, fmt):
    """The base of every mutation is valid: what fails below fails for the mutation."""
    write_files(env / fmt, BASES[fmt]())
    r = run_case(env, fmt, {"format": fmt, "path": str(env / fmt), "test_every": 0})
    assert r.exit_code == 0, r.output


def test_fuzz_bad_datasets_and_options(env):
    rng = random.Random(SEED)
    bases = {fmt: make() for fmt, make in BASES.items()}
    seen: dict[str, set[str]] = {}
    count = 0
    for fmt, n in CASES_PER_FORMAT.items():
        for k in range(n):
            name = f"{fmt}{k}"
            if fmt == "synthetic":
                key, value = SYNTHETIC_BAD[k % len(SYNTHETIC_BAD)]
                r = run_case(env, name, {"format": "synthetic", "synthetic": {"num_views": 4, key: value}})
                # a value the config accepts but the reader refuses is data (1); the lead's config
                # checks (issue 10) refuse some of them before any stage runs (2)
                assert_clean_failure(r, (1, 2), env / "cache", f"synthetic {key}={value}")
                count += 1
                continue
            files = copy.deepcopy(bases[fmt])
            what = MUTATORS[fmt](files, rng)
            seen.setdefault(fmt, set()).add(what)
            root = env / "data" / name
            write_files(root, files)
            r = run_case(env, name, {"format": fmt, "path": str(root), "test_every": 0})
            assert_clean_failure(r, (1,), env / "cache", f"{fmt} case {k} ({what})")
            assert str(root) in r.output or "scene." in r.output, f"{fmt} case {k} ({what}): no path named\n{r.output}"
            count += 1
    assert count >= 200
    assert all(len(kinds) >= 7 for kinds in seen.values()), seen


# command line and file system -------------------------------------------------------------------
def test_bad_command_lines_exit_2(env):
    write_files(env / "ok", BASES["transforms"]())
    cfg = config(env, "ok", {"format": "transforms", "path": str(env / "ok")})
    cases = [["run", str(env / "missing.yaml")], ["run", str(cfg), "--until", "nosuchstage"],
             ["run", str(cfg), "--only", "nosuchstage"], ["run", str(cfg), "--until", "ingest", "--only", "ingest"],
             ["run", str(cfg), "--set", "scene.nope=1"], ["run", str(cfg), "--set", "noequals"],
             ["run", str(cfg), "--set", "scene.downscale=abc"], ["status", str(cfg), "--set", "bad.key=1"],
             ["verify", str(cfg), "nosuchstage"], ["params", str(cfg), "nosuchstage"], ["show", str(cfg), "nosuchstage"],
             ["gc", "--scene", "nosuchscene"], ["run", str(cfg), "--bogus-flag"]]
    (env / "cache").mkdir()
    for args in cases:
        r = runner.invoke(app, args)
        assert r.exit_code == 2, f"{args}: exit {r.exit_code}\n{r.output}"
        assert isinstance(r.exception, SystemExit) and "Traceback" not in r.output, args


def test_bad_config_files(env):
    bad = {"notyaml.yaml": "name: [unclosed\n", "list.yaml": "- 1\n- 2\n", "section.yaml": "scene: 3\n",
           "binary.yaml": b"\xff\xfe\x00\x01"}
    for name, content in bad.items():
        p = env / name
        p.write_bytes(content if isinstance(content, bytes) else content.encode())
        r = runner.invoke(app, ["run", str(p)])
        assert r.exit_code == 2, f"{name}: {r.output}"
        assert isinstance(r.exception, SystemExit) and "Traceback" not in r.output
    folder = env / "folder.yaml"
    folder.mkdir()
    r = runner.invoke(app, ["run", str(folder)])
    assert r.exit_code in (1, 2) and isinstance(r.exception, SystemExit), r.output
    assert str(folder) in r.output


@pytest.mark.parametrize("which", ["ECONSG_CACHE", "ECONSG_OUTPUTS"])
@pytest.mark.parametrize("how", ["is a file", "under a file"])
def test_cache_or_outputs_path_that_is_a_file(env, monkeypatch, which, how):
    write_files(env / "ok", BASES["transforms"]())
    cfg = config(env, "ok", {"format": "transforms", "path": str(env / "ok")})
    blocker = env / "blocker"
    blocker.write_text("a file")
    monkeypatch.setenv(which, str(blocker if how == "is a file" else blocker / "sub"))
    for args in (["run", str(cfg), "-q"], ["status", str(cfg)]):
        r = runner.invoke(app, args)
        assert r.exit_code == 1, r.output
        assert isinstance(r.exception, SystemExit) and "Traceback" not in r.output
        assert str(blocker) in r.output and "is a file" in r.output
    if which == "ECONSG_CACHE":
        for args in (["gc"], ["verify"]):
            r = runner.invoke(app, args)
            assert r.exit_code == 1 and str(blocker) in r.output, r.output


def test_unwritable_cache_and_full_disk_are_one_line_errors(env, monkeypatch):
    """Root ignores permissions here and no small file system can be mounted, so the failing
    writes are simulated: an OSError as the kernel raises it (EACCES, ENOSPC) from a write."""
    import errno
    import os

    from pipeline import integrity

    write_files(env / "ok", BASES["transforms"]())
    cfg = config(env, "ok", {"format": "transforms", "path": str(env / "ok")})
    for code in (errno.EACCES, errno.ENOSPC, errno.EROFS):
        def refuse(target, code=code):
            raise OSError(code, os.strerror(code), str(target))

        monkeypatch.setattr(integrity, "write_manifest", refuse)
        r = runner.invoke(app, ["run", str(cfg), "-q"])
        assert r.exit_code == 1 and isinstance(r.exception, SystemExit), r.output
        errors = [l for l in r.output.splitlines() if l.startswith("error:")]
        assert len(errors) == 1 and os.strerror(code) in errors[0] and ".tmp-" in errors[0], r.output
        assert not list((env / "cache").rglob("*.zarr"))  # the temporary is removed


def test_gc_waits_for_the_scene_lock(env):
    """gc holds the lock a run holds: with --no-wait it refuses while another process has it."""
    import fcntl

    write_files(env / "ok", BASES["transforms"]())
    cfg = config(env, "ok", {"format": "transforms", "path": str(env / "ok"), "test_every": 0})
    assert runner.invoke(app, ["run", str(cfg), "-q"]).exit_code == 0
    lock = env / "cache" / "ok" / ".lock"
    holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import fcntl, sys, time
        fh = open({str(lock)!r}, "a+"); fcntl.flock(fh, fcntl.LOCK_EX); fh.write("pid test\\n"); fh.flush()
        print("held", flush=True); time.sleep(30)""")], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        r = runner.invoke(app, ["gc", "--no-wait"])
        assert r.exit_code == 1 and "is being run by" in r.output, r.output
    finally:
        holder.kill()
        holder.wait()
    assert runner.invoke(app, ["gc", "--no-wait"]).exit_code == 0


def test_real_subprocesses_print_no_traceback(tmp_path):
    """The installed command line with the real stage graph, in a fresh process."""
    files = BASES["transforms"]()
    files["transforms.json"]["frames"][1]["transform_matrix"][0][0] = "x"
    write_files(tmp_path / "bad", files)
    cfg = config(tmp_path, "bad", {"format": "transforms", "path": str(tmp_path / "bad")})
    (tmp_path / "afile").write_text("x")
    env = {**__import__("os").environ, "PYTHONPATH": str(ROOT), "ECONSG_CACHE": str(tmp_path / "cache"),
           "ECONSG_OUTPUTS": str(tmp_path / "out")}
    cases = [(["run", str(cfg), "-q"], env, 1, "frames[1].transform_matrix"),
             (["status", str(cfg)], {**env, "ECONSG_CACHE": str(tmp_path / "afile")}, 1, "is a file"),
             (["run", str(tmp_path / "nope.yaml")], env, 2, "does not exist")]
    for args, e, code, text in cases:
        p = subprocess.run([sys.executable, "-m", "pipeline.cli", *args], capture_output=True, text=True, env=e,
                           cwd=ROOT, timeout=120)
        assert p.returncode == code, p.stdout + p.stderr
        assert "Traceback" not in p.stderr + p.stdout and text in p.stderr, p.stderr
    assert not list((tmp_path / "cache").rglob("*.zarr")) if (tmp_path / "cache").exists() else True
