"""What a robot installs: requirements-runtime.txt pins what requirements.txt pins."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def pins(path: Path) -> dict[str, str]:
    out = {}
    for line in path.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line and not line.startswith("-"):
            name, version = line.split("==")
            out[name.strip().lower()] = version.strip()
    return out


def test_runtime_requirements_pin_the_training_versions() -> None:
    runtime = pins(ROOT / "requirements-runtime.txt")
    training = pins(ROOT / "requirements.txt")
    assert set(runtime) == {"numpy", "safetensors"}
    assert {name: training[name] for name in runtime} == runtime
    assert "-r requirements-ros.txt" in (ROOT / "requirements-runtime.txt").read_text()
