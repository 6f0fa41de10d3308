"""Task names: all 50 Metaworld v3 tasks by short or full name, Adroit, close-match errors."""

import pytest

from flowpolicy.sim_worker.tasks import ADROIT_TASKS, METAWORLD_TASKS, TaskError, resolve_task

pytestmark = pytest.mark.unit


def test_task_list_is_metaworlds():
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    assert sorted(METAWORLD_TASKS) == sorted(k[:-3] for k in ALL_V3_ENVIRONMENTS)
    assert len(METAWORLD_TASKS) == 50


@pytest.mark.parametrize("name", ["assembly", "assembly-v3", "ASSEMBLY-V3 "])
def test_short_and_full_names(name):
    t = resolve_task(name)
    assert (t.name, t.env_id, t.kind) == ("assembly", "assembly-v3", "metaworld")
    assert t.family.max_steps == 200 and t.family.image_size == 128


def test_adroit_names():
    for short, env_id in ADROIT_TASKS.items():
        assert resolve_task(short).env_id == env_id
        assert resolve_task(env_id).name == short
        assert resolve_task(short).family.image_size == 84
    assert resolve_task("hammer").kind == "metaworld"


def test_unknown_task_lists_close_matches():
    with pytest.raises(TaskError) as e:
        resolve_task("drawer")
    assert str(e.value) == "unknown task 'drawer'; did you mean: drawer-close, drawer-open"
    with pytest.raises(TaskError, match="did you mean: assembly"):
        resolve_task("asembly")
    with pytest.raises(TaskError, match="known: assembly, basketball"):
        resolve_task("zzzz")
