"""``ignota worlds``: the built-in worlds named by the contract, as text and JSON."""

from __future__ import annotations

import json

from ignota.models.worlds import WORLDS, make_world

from ._run import ignota, in_process

CONTRACT = ["tiger", "grid-4x3", "mouse-maze", "mouse-maze-mdp", "load-unload", "m-maze",
            "small-maze", "small-maze-stochastic", "tunnels"]


def test_worlds_json_lists_every_world_with_its_sizes():
    result = ignota("worlds", "--json")  # end to end, in a subprocess
    assert result.returncode == 0, result.stderr
    rows = json.loads(result.stdout)["worlds"]
    assert [r["name"] for r in rows] == list(WORLDS)
    assert set(CONTRACT) <= {r["name"] for r in rows}
    for row in rows:
        model = make_world(row["name"])
        assert (row["states"], row["actions"], row["observations"]) == (
            model.num_states, model.num_actions, model.num_observations)
        assert row["discount"] == model.discount


def test_worlds_text_names_each_world(capsys):
    result = in_process(capsys, "worlds")
    assert result.returncode == 0, result.stderr
    names = [line.split()[0] for line in result.stdout.strip().splitlines()]
    assert names == list(WORLDS)
