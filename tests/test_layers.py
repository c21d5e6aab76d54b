"""The layers' imports point down only, with no cycle: every ``import`` of every module of the package,
at the top or inside a function, is checked against the layer table (README: What is here)."""

import ast
import pkgutil
from pathlib import Path

import jaxforge

#: Layer of every module, by the longest matching prefix; a module may import its own layer and the ones below.
LAYERS = {
    "jaxforge.batching": 0,  # a tracing aid for vmap (scan carries batched from the start), imports nothing of jaxforge
    "jaxforge.physics": 0,
    "jaxforge.twin": 1,
    "jaxforge.twin.plot": 1,
    "jaxforge.estimate": 2,  # the bar's state from the line's measurements, with the twin as the model
    "jaxforge.calibrate": 2,  # the twin fitted to the line's logs (replay, fit, synthetic logs, report figure)
    "jaxforge.env": 3,
    "jaxforge.env.production": 3,  # continuous production: a shift of bars end to end, unannounced stops
    "jaxforge.devices": 4,
    "jaxforge.agents": 4,
    "jaxforge.agents.distributed": 4,  # jax.distributed for the trainers, importing nothing of jaxforge
    "jaxforge.control": 4,  # controllers that optimise through the twin (MPC): beside the agents, used by evaluate and deploy
    "jaxforge.evaluate": 5,  # the evaluation library: controllers, rollouts, the suite, figures
    "jaxforge.evaluate.seeds": 5,  # results over training seeds: bootstrap interval, IQM
    "jaxforge.evaluate.shifts": 5,  # shifts of continuous production: every controller on the same shifts, figures
    "jaxforge.experiment": 6,
    "jaxforge.experiment.sweep": 6,  # sweeps in one jit: the --sweep grid, its traced values, the report
    # applications
    "jaxforge.twin.cli": 7, "jaxforge.twin.__main__": 7,
    "jaxforge.training": 7, "jaxforge.search": 7, "jaxforge.gym": 7, "jaxforge.deploy": 7,
    "jaxforge.deploy.hmi": 7,  # the operator screen: an OPC-UA reader of the PLC and of the controller's record
    "jaxforge.deploy.aggregate": 7,  # the aggregating server: one session on the PLC, its address space re-served
    "jaxforge.calibrate.cli": 7, "jaxforge.calibrate.__main__": 7,
    "jaxforge.evaluate.cli": 7, "jaxforge.evaluate.table": 7, "jaxforge.evaluate.__main__": 7,
}
ROOT = Path(jaxforge.__file__).parent


def layer(module: str) -> int:
    best = max((p for p in LAYERS if module == p or module.startswith(p + ".")), key=len, default=None)
    assert best is not None, f"{module} has no layer in LAYERS"
    return LAYERS[best]


def modules():
    for info in pkgutil.walk_packages([str(ROOT)], prefix="jaxforge."):
        yield info.name


def source(module: str) -> Path:
    rel = Path(*module.split(".")[1:])
    return ROOT / rel / "__init__.py" if (ROOT / rel).is_dir() else (ROOT / rel).with_suffix(".py")


def imports(module: str) -> set:
    tree = ast.parse(source(module).read_text())
    package = module if source(module).name == "__init__.py" else module.rsplit(".", 1)[0]
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.startswith("jaxforge")}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                name = f"{base}.{node.module}" if node.module else base
            else:
                name = node.module or ""
            if name.startswith("jaxforge"):
                out.add(name)
                # ``from jaxforge.env import wrappers`` imports a module, not a name
                out |= {f"{name}.{a.name}" for a in node.names if source(f"{name}.{a.name}").exists()}
    return {m for m in out if m != "jaxforge"}


def test_every_module_imports_only_its_own_layer_and_those_below():
    found = list(modules())
    assert {"jaxforge.env.wrappers", "jaxforge.experiment.config", "jaxforge.training"} <= set(found)
    bad = [(m, dep) for m in found for dep in imports(m) if layer(dep) > layer(m)]
    assert not bad, "imports pointing up: " + ", ".join(f"{m} -> {d}" for m, d in bad)


def test_there_is_no_import_cycle():
    graph = {m: {d for d in imports(m) if source(d).exists()} for m in modules()}
    # A package's __init__ re-exporting its own modules is not a cycle of layers: drop parent -> child edges.
    graph = {m: {d for d in deps if not d.startswith(m + ".")} for m, deps in graph.items()}
    state, stack = {}, []

    def visit(m):
        state[m] = "open"
        stack.append(m)
        for d in graph.get(m, ()):
            if state.get(d) == "open":
                raise AssertionError("import cycle: " + " -> ".join(stack[stack.index(d):] + [d]))
            if d not in state:
                visit(d)
        stack.pop()
        state[m] = "done"

    for m in graph:
        if m not in state:
            visit(m)


def test_the_checker_sees_an_upward_import():
    """The rule is real: a physics module importing the env would be caught."""
    assert layer("jaxforge.physics.heat") < layer("jaxforge.env.wrappers") < layer("jaxforge.experiment.cli")
    assert "jaxforge.env.scenarios" in imports("jaxforge.env.wrappers")
    assert "jaxforge.experiment" in imports("jaxforge.training")  # a lazy import inside a function counts too
    assert "jaxforge.experiment.evaluation" in imports("jaxforge.evaluate.cli")
