"""The docs stay in step with what they describe."""
import re
from pathlib import Path

RESULTS = Path(__file__).resolve().parent.parent / "benchmarks" / "results"


def test_results_index_names_every_entry_and_nothing_else():
    """benchmarks/results/README.md has one row per folder or file beside it, and each row's
    entry exists: a new result is indexed when it lands, a removed one leaves no stale row."""
    index = (RESULTS / "README.md").read_text()
    listed = re.findall(r"^\| `([^`]+?)/?` \|", index, flags=re.MULTILINE)
    present = sorted(p.name for p in RESULTS.iterdir() if p.name != "README.md")
    assert sorted(set(listed)) == sorted(listed), "an entry is indexed twice"
    assert sorted(set(present) - set(listed)) == [], "not in benchmarks/results/README.md"
    assert sorted(set(listed) - set(present)) == [], "indexed but not in benchmarks/results/"


README = RESULTS.parent.parent / "README.md"
FETCH_README = README.parent / "envs" / "fetch" / "README.md"


def readme_python_blocks(path=README):
    """A markdown file's ```python blocks, in order."""
    return re.findall(r"^```python\n(.*?)^```", path.read_text(), flags=re.MULTILINE | re.DOTALL)


def test_readme_environment_example_runs_as_written():
    """The README's first block (the environment API) runs verbatim and does what its comments say."""
    import jax.numpy as jnp
    import numpy as np

    namespace = {}
    exec(compile(readme_python_blocks()[0], "README.md", "exec"), namespace)
    env, state, g, relabelled, resumed = (namespace[k] for k in ("env", "state", "g", "relabelled", "resumed"))
    envs = namespace["envs"]
    assert {"BitFlip", "GridWorld", "PointReach", "FetchReach", "FetchPush", "FetchSlide",
            "FetchPickAndPlace"} <= set(envs.names())
    np.testing.assert_array_equal(np.asarray(g), np.asarray(state.obs["achieved_goal"]))
    np.testing.assert_array_equal(np.asarray(relabelled.obs["desired_goal"]), np.asarray(g))
    assert bool(relabelled.info["is_success"])  # a state reaches its own achieved goal
    for k in state.obs:  # restoring the state with goal g is relabelling it with g
        np.testing.assert_array_equal(np.asarray(resumed.obs[k]), np.asarray(relabelled.obs[k]), err_msg=k)
    assert float(env.compute_reward(g, g)) == float(relabelled.reward)  # GridWorld's +10
    assert float(env.compute_reward(g, state.obs["desired_goal"])) == float(state.reward)
    batched = env.compute_reward(jnp.stack([g, g]), jnp.stack([g, state.obs["desired_goal"]]))
    assert batched.shape == (2,)


def test_readme_api_examples_name_what_exists():
    """In every block of README.md and envs/fetch/README.md the imports work, every ``module.attribute``
    exists, and every config built from literal arguments constructs and validates (its fields exist,
    its values pass): a renamed function or config field cannot leave the examples stale.  The
    training examples are not run here (test_discrete.py, test_continuous.py, test_ppo.py train at
    CPU scale)."""
    import ast
    import dataclasses
    import types

    namespace, checked = {}, 0
    blocks = [(f"README.md block {n}", b) for n, b in enumerate(readme_python_blocks(), start=1)]
    blocks += [(f"envs/fetch/README.md block {n}", b) for n, b in enumerate(readme_python_blocks(FETCH_README), start=1)]
    for n, block in blocks:
        tree = ast.parse(block)
        for node in tree.body:
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                exec(compile(ast.Module([node], []), n, "exec"), namespace)
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name):
                base = namespace.get(node.value.id)
                if isinstance(base, types.ModuleType):
                    assert hasattr(base, node.attr), f"{n}: {node.value.id}.{node.attr} does not exist"
                    checked += 1
            if isinstance(node, ast.Call):
                try:
                    func = eval(compile(ast.Expression(node.func), n, "eval"), dict(namespace))
                except (NameError, AttributeError):  # bound at run time (env, trainer ...), or a
                    continue  # missing attribute, which the Attribute node under it reports
                if isinstance(func, type) and dataclasses.is_dataclass(func):
                    fields = {f.name for f in dataclasses.fields(func)}
                    unknown = {k.arg for k in node.keywords} - fields
                    assert not unknown, f"{n}: {func.__name__} has no field(s) {sorted(unknown)}"
                    try:
                        kwargs = {k.arg: ast.literal_eval(k.value) for k in node.keywords}
                    except ValueError:  # an argument that is no literal (a loop variable)
                        continue
                    config = func(**kwargs)
                    if hasattr(config, "validate"):  # trainer configs validate in make_train (sweeps trace them)
                        config.validate()
                    checked += 1
    assert checked >= 20, checked  # the walk really looked at the blocks


def test_fetch_readme_lists_every_config_field():
    """envs/fetch/README.md's example names FetchConfig's fields, all of them and no others."""
    import dataclasses

    from envs.fetch import FetchConfig

    listed = re.search(r"# config: (.*)", readme_python_blocks(FETCH_README)[0]).group(1)
    assert sorted(listed.replace(" ", "").split(",")) == sorted(f.name for f in dataclasses.fields(FetchConfig))
