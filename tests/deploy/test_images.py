"""What each container image holds is enough to run its service: the files its Dockerfile copies and the
packages it installs cover everything the service imports, at run time included (imports inside functions,
the motion service's SLU hook named in its settings, the health check compose runs), and the artefacts its
settings and compose name by default. No Docker engine here, so the check is static: the import graph of
the repository's own modules, followed from each service's entry points, against the Dockerfile's COPY and
pip lines. It also keeps the services independent: a service imports only shared/ and its own folder, so
each image can be swapped or moved alone."""
from __future__ import annotations

import ast
import importlib.metadata
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from services.camera.config import CameraSettings
from services.motion.config import MotionSettings
from services.pose2d.config import Pose2DSettings
from services.shield.config import ShieldSettings
from services.viewer.config import ViewerSettings
from tests.conftest import ROOT
from tests.deploy.compose_config import compose_config

REPO_PACKAGES = {"services", "shared", "__future__"}
# Import names whose distribution is not installed in the test venv (the YOLO extra lives in .venv-yolo).
DISTRIBUTION_OF = {"ultralytics": "ultralytics", "yaml": "pyyaml", "PIL": "pillow"}


@dataclass(frozen=True)
class Image:
    service: str
    dockerfile: str
    settings: type
    # Packages the image may lack: imported only by a backend that another image provides (that image is
    # checked with the backend selected).
    optional: frozenset[str] = frozenset()
    # Extra entry points the image runs (besides python -m services.<service> and the health check).
    entries: tuple[str, ...] = ()


IMAGES = [
    Image("camera", "services/camera/Dockerfile", CameraSettings),
    Image("pose2d", "services/pose2d/Dockerfile", Pose2DSettings,
          optional=frozenset({"torch", "tqdm", "ultralytics"})),
    Image("pose2d", "services/pose2d/Dockerfile.yolo", Pose2DSettings,
          entries=("services/pose2d/yolo_detector.py", "services/pose2d/slu_2d.py")),
    Image("motion", "services/motion/Dockerfile", MotionSettings),
    Image("shield", "services/shield/Dockerfile", ShieldSettings),
    Image("viewer", "services/viewer/Dockerfile", ViewerSettings),
]


def _module_file(module: str) -> Path | None:
    p = ROOT.joinpath(*module.split("."))
    if p.with_suffix(".py").is_file():
        return p.with_suffix(".py")
    return p / "__init__.py" if (p / "__init__.py").is_file() else None


def _guarded(tree: ast.AST) -> set[int]:
    """Imports inside ``try: ... except ImportError``: the code is written to run without them."""
    out: set[int] = set()
    for node in ast.walk(tree):
        catches = {h.type.id for h in getattr(node, "handlers", ()) if isinstance(h.type, ast.Name)}
        if isinstance(node, ast.Try) and catches & {"ImportError", "ModuleNotFoundError"}:
            out |= {id(n) for stmt in node.body for n in ast.walk(stmt)}
    return out


def _imports(path: Path) -> list[tuple[str, tuple[str, ...]]]:
    """(module, imported names) of every import statement in the file, in functions too, except those the
    code guards with ``except ImportError``."""
    package = ".".join(path.relative_to(ROOT).parent.parts)
    out: list[tuple[str, tuple[str, ...]]] = []
    tree = ast.parse(path.read_text(), str(path))
    guarded = _guarded(tree)
    for node in ast.walk(tree):
        if id(node) in guarded:
            continue
        if isinstance(node, ast.Import):
            out += [(a.name, ()) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")[:len(package.split(".")) - node.level + 1]
                base = ".".join(parts + ([node.module] if node.module else []))
            out.append((base, tuple(a.name for a in node.names)))
    return out


@dataclass
class Closure:
    files: set[Path] = field(default_factory=set)
    third_party: dict[str, set[str]] = field(default_factory=dict)  # import name -> files importing it


def import_closure(entries: list[Path]) -> Closure:
    """The repository files the entries import, transitively (parent packages' __init__ included), and the
    third-party top-level modules those files import."""
    c, todo = Closure(), list(entries)
    while todo:
        f = todo.pop()
        if f in c.files:
            continue
        c.files.add(f)
        for module, names in _imports(f):
            top = module.split(".")[0]
            if top in REPO_PACKAGES:
                parts = module.split(".")
                todo += [m for i in range(1, len(parts) + 1) if (m := _module_file(".".join(parts[:i])))]
                todo += [m for n in names if (m := _module_file(f"{module}.{n}"))]
            elif top not in sys.stdlib_module_names:
                c.third_party.setdefault(top, set()).add(str(f.relative_to(ROOT)))
    return c


def _hook_modules(settings: type) -> list[Path]:
    """Modules that a service loads by name from a 'package.module:factory' default (motion's SLU hook)."""
    out = []
    for f in settings.model_fields.values():
        if isinstance(f.default, str) and re.fullmatch(r"(services|shared)(\.\w+)+:\w+", f.default):
            out.append(_module_file(f.default.split(":")[0]))
    assert None not in out
    return out  # type: ignore[return-value]


@dataclass
class Dockerfile:
    copies: list[tuple[list[str], str]]  # (sources, destination)
    pip_lines: list[str]
    env: dict[str, str]

    @classmethod
    def parse(cls, path: Path) -> Dockerfile:
        text = re.sub(r"\\\n", " ", path.read_text())
        copies, pips, env = [], [], {}
        for line in text.splitlines():
            words = line.split()
            if not words or words[0].startswith("#"):
                continue
            if words[0] == "COPY":
                assert not any(w.startswith("--from") for w in words), "multi-stage COPY: extend this test"
                copies.append((words[1:-1], words[-1]))
            elif words[0] == "RUN" and "pip install" in line:
                pips.append(line)
            elif words[0] == "ENV":
                env.update(dict(w.split("=", 1) for w in words[1:]))
        return cls(copies, pips, env)

    def copied(self, repo_path: str) -> bool:
        """Is this repository file in the image (at the same path under the workdir)?"""
        for sources, _ in self.copies:
            for s in sources:
                if repo_path == s or (s.endswith("/") and repo_path.startswith(s)):
                    return True
        return False

    def source_of(self, image_path: str) -> Path:
        """The repository file that a pip line names by its path in the image."""
        name = Path(image_path).name
        for sources, dest in self.copies:
            for s in sources:
                if Path(s).name == name and (dest.endswith("/") and image_path == dest + name or image_path == dest):
                    return ROOT / s
        raise AssertionError(f"{image_path} is not copied into the image")

    def packages(self) -> tuple[set[str], dict[str, str]]:
        """(distributions installed, their pins): every -r file's names, pinned by its -c file."""
        names: set[str] = set()
        pins: dict[str, str] = {}
        for line in self.pip_lines:
            for cmd in line.split("&&"):
                args = cmd.split()
                reqs = [self.source_of(args[i + 1]) for i, a in enumerate(args) if a == "-r"]
                cons = [self.source_of(args[i + 1]) for i, a in enumerate(args) if a == "-c"]
                pinned = {k: v for c in cons for k, v in _requirements(c).items()}
                for r in reqs:
                    for name, spec in _requirements(r).items():
                        names.add(name)
                        pins[name] = spec or pinned.get(name, "")
        return names, pins


def _requirements(path: Path) -> dict[str, str]:
    out = {}
    for line in path.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line and not line.startswith("-"):
            name, _, spec = line.partition("==")
            out[_norm(name)] = spec
    return out


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _distribution(import_name: str) -> str:
    dists = importlib.metadata.packages_distributions().get(import_name)
    return _norm(dists[0] if dists else DISTRIBUTION_OF.get(import_name, import_name))


def _entries(image: Image) -> list[Path]:
    return ([ROOT / "services" / image.service / "__main__.py", ROOT / "shared/healthcheck.py"]
            + _hook_modules(image.settings) + [ROOT / e for e in image.entries])


@pytest.mark.parametrize("image", IMAGES, ids=lambda i: i.dockerfile)
def test_image_holds_every_module_the_service_imports(image: Image) -> None:
    closure = import_closure(_entries(image))
    mine = ("shared/", f"services/{image.service}/", "services/__init__.py")
    foreign = sorted(str(f.relative_to(ROOT)) for f in closure.files if not str(f.relative_to(ROOT)).startswith(mine))
    assert not foreign, f"{image.service} imports another service's modules (move shared code to shared/): {foreign}"
    docker = Dockerfile.parse(ROOT / image.dockerfile)
    missing = sorted(str(f.relative_to(ROOT)) for f in closure.files if not docker.copied(str(f.relative_to(ROOT))))
    assert not missing, f"{image.dockerfile} does not copy {missing}"


@pytest.mark.parametrize("image", IMAGES, ids=lambda i: i.dockerfile)
def test_image_installs_every_package_the_service_imports_pinned(image: Image) -> None:
    closure = import_closure(_entries(image))
    installed, pins = Dockerfile.parse(ROOT / image.dockerfile).packages()
    assert installed, f"{image.dockerfile}: no pip install -r line found"
    needed = {_distribution(m): files for m, files in closure.third_party.items()}
    lacking = {d: sorted(f)[:3] for d, f in needed.items() if d not in installed and d not in image.optional}
    assert not lacking, f"{image.dockerfile} lacks packages the service imports: {lacking}"
    unpinned = sorted(n for n, spec in pins.items() if not spec)
    assert not unpinned, f"{image.dockerfile}: no pinned version for {unpinned}"
    stale = sorted(image.optional - set(needed))
    assert not stale, f"{image.dockerfile}: 'optional' lists {stale}, which the service does not import"
    assert not image.optional & installed, f"{image.dockerfile} installs what it lists as optional"


def test_optional_packages_are_what_the_yolo_image_adds() -> None:
    """The sim pose2d image may lack exactly what the YOLO image installs for the backend."""
    sim = next(i for i in IMAGES if i.dockerfile.endswith("pose2d/Dockerfile"))
    yolo, _ = Dockerfile.parse(ROOT / "services/pose2d/Dockerfile.yolo").packages()
    assert sim.optional <= yolo
    assert Dockerfile.parse(ROOT / "services/pose2d/Dockerfile.yolo").env.get("HRC_POSE2D_BACKEND") == "yolo"


def _default_artefacts(image: Image) -> set[str]:
    paths = {f.default for f in image.settings.model_fields.values()
             if isinstance(f.default, str) and f.default.startswith("models/")}
    env = compose_config(profiles=("viewer",))["services"][image.service].get("environment", {})
    paths |= {v for v in env.values() if isinstance(v, str) and v.startswith("models/")}
    return paths


@pytest.mark.parametrize("image", [i for i in IMAGES if i.dockerfile.endswith("/Dockerfile")],
                         ids=lambda i: i.service)
def test_image_holds_the_artefacts_its_defaults_name(image: Image) -> None:
    docker = Dockerfile.parse(ROOT / image.dockerfile)
    arts = _default_artefacts(image)
    for a in arts:
        assert (ROOT / a).is_file(), f"{image.service} names {a} by default, which is not in the repository"
    missing = sorted(a for a in arts if not docker.copied(a))
    assert not missing, f"{image.dockerfile} does not copy the artefacts its settings/compose name: {missing}"


def test_the_analysis_sees_lazy_imports_and_foreign_modules(tmp_path: Path) -> None:
    """The checks above can fail: an import inside a function and a relative import are both followed."""
    c = import_closure([ROOT / "services/pose2d/service.py"])
    assert ROOT / "services/pose2d/yolo_detector.py" in c.files  # imported inside a function
    assert "ultralytics" in c.third_party and "torch" in c.third_party
    d = Dockerfile.parse(ROOT / "services/shield/Dockerfile")
    assert d.copied("shared/codec.py") and not d.copied("services/motion/model.py")
    installed, _ = d.packages()
    assert "numpy" in installed and "torch" not in installed and "scipy" not in installed
