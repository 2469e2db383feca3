"""--grid: SETTING=V1,V2 specs, their product as runs, and how the points pack into programs."""
import pytest

from boxd_mjx.training import build, grid, pack
from boxd_mjx.training.config import ConfigError, TrainConfig


def test_a_grid_is_the_product_of_its_settings_values():
    specs = ["lr=1e-4,3e-4", "dropout=0.01,0.1", "schedule=step,linear,fixed:0.5"]
    points = grid.expand(TrainConfig(algo="boxd-td3"), grid.parse(specs))
    assert len(points) == 12
    assert points[0].settings == {"lr": 1e-4, "dropout": 0.01, "schedule": "step"}
    assert points[-1].label == "lr-0.0003_dropout-0.1_schedule-fixed-0.5"
    assert points[-1].config.lr == 3e-4 and points[-1].config.schedule == "fixed:0.5"
    assert len({p.label for p in points}) == 12
    sizes = grid.parse(["hidden_sizes=64x64,256x256x256", "overlap=true,false", "boxd_n=2,10"])
    assert sizes == [("hidden_sizes", ((64, 64), (256, 256, 256))), ("overlap", (True, False)), ("boxd_n", (2, 10))]


@pytest.mark.parametrize("spec, message", [
    ("lr", "write SETTING=VALUE1,VALUE2"),
    ("learning_rate=1e-4", "not a setting a grid can vary"),
    ("out=a,b", "not a setting a grid can vary"),
    ("lr=fast", "'fast' is not a number"),
    ("boxd_n=2.5", "is not an integer"),
    ("lr=1e-4,1e-4", "a value appears twice"),
])
def test_bad_grids_are_named_before_anything_runs(spec, message):
    with pytest.raises(ConfigError, match=message):
        grid.parse([spec])
    with pytest.raises(ConfigError, match="given twice"):
        grid.parse(["lr=1e-4", "lr=3e-4"])


def test_leaf_points_share_one_program_and_shape_points_get_their_own_group():
    base = TrainConfig(task="cartpole-balance", algo="boxd-td3", seeds="0-1", steps=1000, warmup=100)
    leaves = grid.expand(base, grid.parse(["lr=1e-4,3e-4", "dropout=0.01,0.1", "schedule=step,linear"]))
    resolved = [build.settle(p.config, "cpu") for p in leaves]
    assert pack.plan(resolved) == [list(range(8))]
    learners = [build.make_learner(c) for c in resolved]
    assert len({pack.group_key(c, l) for c, l in zip(resolved, learners)}) == 1  # one group: rows of one vmap
    shapes = grid.expand(base, grid.parse(["boxd_k=2,4"]))
    resolved = [build.settle(p.config, "cpu") for p in shapes]
    assert pack.plan(resolved) == [[0, 1]]  # one program ...
    assert len({pack.group_key(c, build.make_learner(c)) for c in resolved}) == 2  # ... of two groups
    steps = [build.settle(p.config, "cpu") for p in grid.expand(base, grid.parse(["steps=1000,2000"]))]
    assert pack.plan(steps) == [[0], [1]]  # another step budget is another program
