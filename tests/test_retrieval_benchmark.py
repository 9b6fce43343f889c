"""benchmarks/retrieval.py as a script: its JSON, the margin runs on one pile, bad input."""

import json
import pathlib
import subprocess
import sys

BENCH = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "retrieval.py"


def _run(env, *args, timeout=600):
    return subprocess.run([sys.executable, str(BENCH), *args], capture_output=True, text=True,
                          timeout=timeout, env=env)


def test_margin_runs_share_one_pile_and_report_the_fastest_particle(checkout_env):
    out = _run(checkout_env, "--scenes", "sofa", "--resolution-scale", "4", "--attempts", "1",
               "--contact-margins", "0.003", "--ieee-math", "--json")
    assert out.returncode == 0, out.stderr
    first, margin = json.loads(out.stdout)
    assert first["contact_margin"] == 0.006 and abs(margin["contact_margin"] - 0.003) < 1e-9
    # one pile for both: the same particles and settled crossings, the ratio to the first
    assert margin["particles"] == first["particles"] and first["wall_ratio_to_first_run"] == 1
    assert margin["crossings_before"] == first["crossings_before"]
    # every substep's contact passes had valid lists, and IEEE sums: the margin changed
    # the cost only
    assert first["missed_substeps"] == margin["missed_substeps"] == 0
    assert margin["same_outcomes_as_first_run"]
    assert margin["crossings_after"] == first["crossings_after"]
    # a retrieval lifts a garment: something moved, at less than the divergence limit
    assert 0.1 < first["max_particle_speed_median"] < 40.0


def test_bad_margin_is_one_line_before_any_pile(checkout_env):
    out = _run(checkout_env, "--contact-margins", "0", timeout=60)
    assert out.returncode == 2
    assert out.stderr.strip().splitlines()[-1].endswith(
        "--contact-margins 0.0: contact_margin must be in (0, 0.1) m")
