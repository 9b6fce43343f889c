"""Package layering: the simulator knows nothing about scenes or learning."""

import json
import pathlib
import subprocess
import sys

import numpy as np
import pytest


def _modules_after(statement: str) -> list[str]:
    code = f"import json, sys; {statement}; print(json.dumps(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize(
    "statement",
    [
        "import taichi_garment",
        "import taichi_garment.camera, taichi_garment.pointcloud, taichi_garment.viz",
        "import taichi_garment.colliders, taichi_garment.geometry, taichi_garment.usd",
        "import taichi_garment.garments, taichi_garment.garments.cli",
    ],
)
def test_simulator_imports_nothing_from_scenes_or_affordance(statement):
    loaded = _modules_after(statement)
    assert "taichi_garment" in loaded
    leaked = [m for m in loaded if m.split(".")[0] in ("scenes", "affordance")]
    assert leaked == [], f"{statement!r} pulled in {leaked}"


def test_grid_cloth_layout():
    from taichi_garment.geometry.sheet import grid_cloth

    v, f = grid_cloth(3, 0.2, origin=(1.0, 0.0, 0.5))
    assert v.shape == (9, 3) and f.shape == (8, 3)
    np.testing.assert_allclose(v[1], (1.0, 0.1, 0.5))  # j runs along the second axis
    np.testing.assert_allclose(v[3], (1.1, 0.0, 0.5))  # i along the first
    hanging, _ = grid_cloth(3, 0.2, plane="xz")
    np.testing.assert_allclose(hanging[1], (0.0, 0.0, -0.1))
    with pytest.raises(ValueError, match="plane"):
        grid_cloth(3, 0.2, plane="yz")
    np.testing.assert_array_equal(np.unique(f), np.arange(9))  # every vertex used


def test_one_home_per_knob_in_the_affordance_package():
    """Sizes and limits come from scenes.config, parsers from scenes.cli: no affordance
    module restates them (a grep, so a new copy fails here rather than drifting)."""
    import re

    root = pathlib.Path(__file__).resolve().parents[1] / "affordance"
    sources = {p: p.read_text() for p in root.rglob("*.py")}
    assert len(sources) > 10
    for path, text in sources.items():
        code = "\n".join(ln.split("#")[0] for ln in text.splitlines()
                         if not ln.strip().startswith(("#", '"', "'")))
        assert not re.search(r"=\s*4096\b", code), f"{path}: observation size restated"
        assert not re.search(r"<=\s*9\b|0\.005\s*<=", code), f"{path}: pile limits restated"
        assert "argparse.ArgumentParser(" not in code, f"{path}: a parser not from scenes.cli"
