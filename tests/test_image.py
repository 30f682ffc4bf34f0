"""The container image's file set, without Docker: the files the Dockerfile's COPY lines name, taken from a clean
clone (the files git tracks, less .dockerignore), assembled in a temporary folder as the image's WORKDIR, installed
into a fresh venv by the Dockerfile's own RUN lines, and `fasm up exp1-large-fast` run from that install; the wheel
built from the same files holds every module and data file and prints no setuptools warning; the compose file's
zenohd is the eclipse-zenoh release the package pins.

What differs from `docker build`, and why (a fresh venv with every dependency from PyPI takes far longer than the
suite can spend):
- the third-party dependencies are the test environment's: the fresh venv (made without pip) has a .pth file that
  puts the test interpreter's site-packages on its path, and the RUN line's `pip install` gets `--no-deps
  --no-build-isolation` (pip, and setuptools >= 77 from the `test` extra, come from the test environment). FASM itself
  is installed from the assembled files only, as a plain (non-editable) wheel into the fresh venv, which comes first
  on its path; the test checks that `fasm` imports from there (pip finds the test environment's editable FASM too,
  and leaves it alone: "Not uninstalling fasm ..., outside environment");
- `pip` and `python` in the RUN lines are the fresh venv's (first on PATH), not python:3.11-slim's;
- COPY, WORKDIR, ENV, RUN and ENTRYPOINT are modelled here, FROM taken as given (the Dockerfile may use nothing
  else), and .dockerignore with Docker's pattern rules (`*`, `?`, `[...]`, `**`, `!`, a pattern that names a
  folder leaves out its files);
- `fasm up` runs 3 s of plant time (`--duration-s 3`) instead of the task's 45 s: the point is that the file set
  installs and runs, not the run's result, which tests/test_stack.py checks.
The install compiles the kernels afresh (numba's cache is per installed file) and `fasm up` starts the router and
four services: the three tests on the install take one to three minutes on a shared 2-core machine, hence their
longer timeout."""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import pytest
import yaml

from source_tree import PACKAGE_DIR, PYPROJECT, ROOT

DOCKERFILE = (ROOT / "Dockerfile").read_text()
MODELLED = {"FROM", "WORKDIR", "COPY", "ENV", "RUN", "ENTRYPOINT"}
PIP_INSTALL = "pip install"
TEST_ONLY_PIP_FLAGS = "--no-deps --no-build-isolation"
DEMO = ["up", "exp1-large-fast", "--duration-s", "3"]


def instructions(text: str) -> list[tuple[str, str]]:
    """The Dockerfile's (INSTRUCTION, arguments), continuation lines joined, comments and blank lines dropped."""
    out, pending = [], ""
    for line in text.splitlines():
        if not pending and (not line.strip() or line.lstrip().startswith("#")):
            continue
        if pending and line.lstrip().startswith("#"):
            continue  # a comment inside a continued instruction
        if line.rstrip().endswith("\\"):
            pending += line.rstrip()[:-1] + " "
            continue
        word, _, args = (pending + line).strip().partition(" ")
        out.append((word.upper(), args.strip()))
        pending = ""
    return out


def pattern_regex(pattern: str) -> re.Pattern[str]:
    """A .dockerignore pattern (Go's filepath.Match with `**`) as a regex over a context-relative posix path."""
    pattern = str(PurePosixPath(pattern.strip().lstrip("/")))
    regex, i = "", 0
    while i < len(pattern):
        if pattern.startswith("**/", i):
            regex, i = regex + "(?:.*/)?", i + 3
        elif pattern.startswith("**", i):
            regex, i = regex + ".*", i + 2
        elif pattern[i] == "*":
            regex, i = regex + "[^/]*", i + 1
        elif pattern[i] == "?":
            regex, i = regex + "[^/]", i + 1
        elif pattern[i] == "[":
            end = pattern.index("]", i + 1)
            regex, i = regex + "[" + pattern[i + 1:end].replace("\\", "\\\\") + "]", end + 1
        else:
            regex, i = regex + re.escape(pattern[i]), i + 1
    return re.compile(regex)


def ignored(path: str, rules: list[tuple[re.Pattern[str], bool]]) -> bool:
    """Docker's rule: the last pattern that matches the path or one of its parent folders decides."""
    parts = path.split("/")
    prefixes = ["/".join(parts[: n + 1]) for n in range(len(parts))]
    out = False
    for regex, negated in rules:
        if any(regex.fullmatch(p) for p in prefixes):
            out = not negated
    return out


def context_files(root: Path) -> list[str]:
    """The build context of a clean clone of `root`: the files git tracks (as they are in the work tree), less
    those .dockerignore leaves out."""
    listed = subprocess.run(["git", "ls-files", "-z"], cwd=root, capture_output=True, text=True, check=True)
    rules = []
    if (root / ".dockerignore").exists():
        for line in (root / ".dockerignore").read_text().splitlines():
            if line.strip() and not line.lstrip().startswith("#"):
                negated = line.strip().startswith("!")
                rules.append((pattern_regex(line.strip().removeprefix("!")), negated))
    return sorted(f for f in listed.stdout.split("\0") if f and (root / f).is_file() and not ignored(f, rules))


@dataclass
class Image:
    """The file system the Dockerfile builds, under `root` (the image's / is root/), and what it runs."""

    root: Path
    workdir: str = "/"
    env: dict[str, str] = field(default_factory=dict)
    runs: list[tuple[str, str, dict[str, str]]] = field(default_factory=list)  # (command, workdir, env)
    entrypoint: list[str] = field(default_factory=list)

    def host(self, image_path: str) -> Path:
        return self.root / PurePosixPath(image_path).relative_to("/")


def copy(image: Image, args: str, context: Path, files: list[str]) -> None:
    """COPY SRC... DEST from the context: a folder's contents into DEST, a file to DEST (or into it when DEST ends
    with / or there are several sources); a source that matches nothing fails, as in Docker."""
    words = shlex.split(args) if not args.startswith("[") else json.loads(args)
    flags = [w for w in words if w.startswith("--")]
    assert all(f.split("=")[0] in ("--chown", "--chmod", "--link") for f in flags), f"COPY {args}: flags not modelled"
    *sources, dest = [w for w in words if not w.startswith("--")]
    dest_image = str(PurePosixPath(image.workdir) / dest)
    into = dest.endswith("/") or len(sources) > 1 or any(c in s for s in sources for c in "*?[")
    for source in sources:
        regex = pattern_regex(source)
        source_norm = str(PurePosixPath(source))
        matched = False
        for f in files:
            if source_norm == ".":
                rel, matched = f, True
            elif regex.fullmatch(f):
                rel, matched = (PurePosixPath(f).name if into else ""), True
            else:
                parents = [str(p) for p in PurePosixPath(f).parents if str(p) != "."]
                top = next((p for p in parents if regex.fullmatch(p)), None)
                if top is None:
                    continue
                rel, matched = str(PurePosixPath(f).relative_to(top)), True
            target = image.host(str(PurePosixPath(dest_image) / rel) if rel else dest_image)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(context / f, target)
        assert matched, f"COPY {args}: {source} matches no file of the build context"


def build(dockerfile: str, context: Path, root: Path) -> Image:
    """The image's file system under `root` and its RUN lines, from the Dockerfile's instructions."""
    image, files = Image(root), context_files(context)
    for word, args in instructions(dockerfile):
        assert word in MODELLED, f"{word} {args}: tests/test_image.py does not model {word}; model it here"
        if word == "WORKDIR":
            image.workdir = str(PurePosixPath(image.workdir) / args)
            image.host(image.workdir).mkdir(parents=True, exist_ok=True)
        elif word == "COPY":
            copy(image, args, context, files)
        elif word == "ENV":
            pairs = shlex.split(args)
            image.env.update(dict(p.split("=", 1) for p in pairs) if "=" in pairs[0] else {pairs[0]: " ".join(pairs[1:])})
        elif word == "RUN":
            image.runs.append((args, image.workdir, dict(image.env)))
        elif word == "ENTRYPOINT":
            image.entrypoint = json.loads(args)
    return image


def fresh_venv(path: Path) -> Path:
    """A venv without pip whose path ends with the test environment's site-packages (a .pth file) and whose `pip`
    is the test environment's pip installing into it; returns its bin folder."""
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(path)], check=True, timeout=120)
    bin_dir = path / "bin"
    site = subprocess.run([str(bin_dir / "python"), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                          capture_output=True, text=True, check=True).stdout.strip()
    ours = [p for p in sys.path if Path(p).name in ("site-packages", "dist-packages") and Path(p).is_dir()]
    Path(site, "test-environment.pth").write_text("\n".join(ours) + "\n")
    (bin_dir / "pip").write_text(f'#!/bin/sh\nexec "{bin_dir / "python"}" -m pip "$@"\n')
    (bin_dir / "pip").chmod(0o755)
    return bin_dir


def clean_env(bin_dir: Path, extra: dict[str, str]) -> dict[str, str]:
    """The environment of the image's commands: nothing that would import FASM from elsewhere (PYTHONPATH, the
    user's site-packages, the test's venv), the fresh venv first on PATH."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("PYTHONPATH", "PYTHONHOME", "PYTHONUSERBASE", "VIRTUAL_ENV", "PYTHONSTARTUP")}
    env.update(extra, PYTHONNOUSERSITE="1", PATH=f"{bin_dir}{os.pathsep}{env.get('PATH', '')}")
    return env


def run_lines(image: Image, bin_dir: Path, timeout_s: float) -> list[subprocess.CompletedProcess]:
    """Each RUN line in /bin/sh -c (Docker's shell form) in its WORKDIR, `pip install` with the test's flags."""
    done = []
    for command, workdir, env in image.runs:
        if PIP_INSTALL in command:
            command = command.replace(PIP_INSTALL, f"{PIP_INSTALL} {TEST_ONLY_PIP_FLAGS}", 1)
        result = subprocess.run(["/bin/sh", "-c", command], cwd=image.host(workdir), env=clean_env(bin_dir, env),
                                capture_output=True, text=True, timeout=timeout_s)
        done.append(result)
        if result.returncode != 0:
            break
    return done


def installed_files(package: Path) -> set[str]:
    return {str(p.relative_to(package)) for p in package.rglob("*") if p.is_file() and "__pycache__" not in p.parts}


def expected_files() -> set[str]:
    """Every file git tracks in a package-dir folder, where the wheel puts it (fasm/...)."""
    folders = sorted(PACKAGE_DIR.items(), key=lambda kv: -len(kv[1]))
    out = set()
    for f in context_files(ROOT):
        for package, folder in folders:
            if f.startswith(folder + "/"):
                inside = str(PurePosixPath(*package.split(".")[1:], f[len(folder) + 1:]))
                out.add(inside)
                break
    return out


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """The image's file set built and installed by its RUN lines; the install's bin folder and image."""
    tmp = tmp_path_factory.mktemp("image")
    image = build(DOCKERFILE, ROOT, tmp / "root")
    bin_dir = fresh_venv(tmp / "venv")
    results = run_lines(image, bin_dir, timeout_s=280)
    return {"image": image, "bin": bin_dir, "results": results, "tmp": tmp}


def test_the_dockerfile_copies_every_folder_the_package_needs(tmp_path):
    """Fast, and names what is missing: pyproject.toml, its readme and every file of every package-dir folder, in
    the image's WORKDIR at the path the checkout has it."""
    image = build(DOCKERFILE, ROOT, tmp_path)
    app = image.host(image.workdir)
    needed = ["pyproject.toml", PYPROJECT["project"]["readme"]]
    needed += [f for f in context_files(ROOT) if any(f.startswith(folder + "/") for folder in PACKAGE_DIR.values())]
    missing = sorted({f.split("/")[0] if "/" in f else f for f in needed if not (app / f).is_file()})
    assert not missing, f"the image's {image.workdir} lacks {missing}: add a COPY line for each"


def test_the_image_file_set_installs_and_compiles_the_kernels(installed):
    results = installed["results"]
    for r in results:
        assert r.returncode == 0, f"RUN {r.args[-1]}\n{r.stdout[-3000:]}{r.stderr[-3000:]}"
    assert results and len(results) == len(installed["image"].runs)
    where = subprocess.run([str(installed["bin"] / "python"), "-c", "import fasm; print(fasm.__file__)"],
                           env=clean_env(installed["bin"], {}), capture_output=True, text=True, check=True)
    assert Path(where.stdout.strip()).is_relative_to(installed["bin"].parent), where.stdout


def installed_ok(installed) -> None:
    """The install the next tests use worked (test_the_image_file_set_installs_and_compiles_the_kernels says why not)."""
    failed = [r.args[-1] for r in installed["results"] if r.returncode != 0]
    assert installed["results"] and not failed, f"the image's RUN lines failed: {failed}"


def test_the_installed_package_holds_every_module_and_data_file(installed):
    installed_ok(installed)
    package = Path(subprocess.run([str(installed["bin"] / "python"), "-c", "import fasm; print(fasm.__path__[0])"],
                                  env=clean_env(installed["bin"], {}), capture_output=True, text=True,
                                  check=True).stdout.strip())
    assert installed_files(package) == expected_files()
    for data in ("scenarios/exp1-large-fast.toml", "scenarios/cells/ur5-cell.toml", "scenarios/sweeps/safety.toml",
                 "router/router.json5", "router/router-tls.json5", "router/credentials.txt"):
        assert (package / data).is_file(), data


def test_the_demo_runs_from_the_image_install(installed):
    """`fasm up exp1-large-fast` through the image's ENTRYPOINT, from its WORKDIR, with the install's processes."""
    installed_ok(installed)
    image, bin_dir = installed["image"], installed["bin"]
    out = installed["tmp"] / "out"
    argv = image.entrypoint + DEMO + ["--out", str(out)]
    result = subprocess.run(argv, cwd=image.host(image.workdir), env=clean_env(bin_dir, image.env),
                            capture_output=True, text=True, timeout=280)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["provenance"]["git_commit"] == "not a git checkout"  # the installed copy ran, not this checkout
    assert (out / "recording.rrd").stat().st_size > 0
    assert {p.name for p in out.glob("*.png")} >= {"trajectory.png", "safety_H.png", "decay_rates.png"}  # the figures
    for name in ("observer", "controller", "sim", "recorder"):
        assert "stopped; dropped nothing" in (out / f"{name}.log").read_text(), name


def test_without_a_package_folder_the_image_install_fails(tmp_path):
    """The test is live: a Dockerfile without `COPY evaluation evaluation` stops at the RUN line's install with
    the error a user would see."""
    lines = [line for line in DOCKERFILE.splitlines() if line.split()[:2] != ["COPY", "evaluation"]]
    assert len(lines) == len(DOCKERFILE.splitlines()) - 1, "the Dockerfile has no line `COPY evaluation ...`"
    image = build("\n".join(lines), ROOT, tmp_path / "root")
    image.runs = [r for r in image.runs if PIP_INSTALL in r[0]]
    results = run_lines(image, fresh_venv(tmp_path / "venv"), timeout_s=120)
    assert results[-1].returncode != 0
    assert "package directory 'evaluation' does not exist" in results[-1].stdout + results[-1].stderr


def test_the_wheel_builds_without_setuptools_warnings(tmp_path):
    """`pip wheel` of the image's file set: no setuptools warning (licence, data packages), and the wheel holds the
    scenarios, cells, sweeps and router files."""
    import zipfile

    image = build(DOCKERFILE, ROOT, tmp_path / "root")
    result = subprocess.run([sys.executable, "-m", "pip", "wheel", "-v", *TEST_ONLY_PIP_FLAGS.split(), ".", "-w",
                             str(tmp_path / "dist")], cwd=image.host(image.workdir), capture_output=True, text=True,
                            timeout=240)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    warnings = [line for line in (result.stdout + result.stderr).splitlines() if re.search(r"\w+Warning: ", line)]
    assert not warnings, "\n".join(warnings)
    (wheel,) = (tmp_path / "dist").glob("fasm-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    assert {f"fasm/{f}" for f in expected_files()} <= names


def test_the_compose_zenohd_is_the_pinned_eclipse_zenoh():
    """The router image and the Python sessions speak the same zenoh release: the tag of every eclipse/zenoh image
    in docker-compose.yml equals the version the stack extra pins (==)."""
    pins = [d for d in PYPROJECT["project"]["optional-dependencies"]["stack"] if d.startswith("eclipse-zenoh")]
    assert len(pins) == 1 and re.fullmatch(r"eclipse-zenoh==[0-9.]+", pins[0]), pins
    version = pins[0].split("==")[1]
    services = yaml.safe_load((ROOT / "docker-compose.yml").read_text())["services"]
    images = {name: s["image"] for name, s in services.items() if s.get("image", "").startswith("eclipse/zenoh")}
    assert set(images) == {"router", "cell-router"}
    assert all(image == f"eclipse/zenoh:{version}" for image in images.values()), images


def test_the_ignore_rules_are_dockers():
    """The .dockerignore matcher on the cases its patterns use."""
    rules = [(pattern_regex(p), False) for p in ("**/__pycache__", "out", "**/*.py[cod]", "services/router/certs")]
    assert ignored("shared/__pycache__/x.pyc", rules) and ignored("__pycache__/a", rules)
    assert ignored("out/demo/metrics.json", rules) and not ignored("shared/out.py", rules)
    assert not ignored("docs/out/x.md", rules)  # no **: anchored at the context's root, as Docker's
    assert ignored("tools/a.pyc", rules) and not ignored("tools/a.py", rules)
    assert ignored("services/router/certs/ca.pem", rules) and not ignored("services/router/router.json5", rules)
    assert not ignored("shared/__pycache__/x.pyc", rules + [(pattern_regex("shared/__pycache__"), True)])
