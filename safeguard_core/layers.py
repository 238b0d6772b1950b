"""The architecture map: the layers of ``safeguard_core``, bottom first, and what each holds.

A module in a layer imports only from its own layer and the layers below it (imports inside functions and under
``TYPE_CHECKING`` included), and no module imports another in a circle. ``tests/test_layering.py`` enforces both,
the API reference has one page per layer generated from this table, and ``docs/architecture.md`` draws it.
Plain data, no imports: the map must not depend on what it describes.
"""

from __future__ import annotations

from typing import NamedTuple


class Layer(NamedTuple):
    """One folder of ``safeguard_core``: its name, a title for its API page, and what it holds."""

    name: str
    title: str
    holds: str


#: Bottom first: a layer may import any layer before it in this tuple, never one after it.
LAYERS: tuple[Layer, ...] = (
    Layer(
        "contract",
        "The plugin contract",
        "What every plugin speaks: the component kinds, the register hooks, the registry, the errors, the world "
        "and reference types, and the checks every plugin answer passes through.",
    ),
    Layer(
        "analysis",
        "The analysis",
        "The paper's math, one module per equation or algorithm: recursive reachability (Eqn 13), the "
        "non-recursive baseline, the safety check (Eqn 14), the time-interval sets between steps, the risk bound, "
        "the plan certificate, the compiled kernels, the coverage statistics.",
    ),
    Layer(
        "planning",
        "Planning",
        "Algorithm 1 and its candidate samplers, the run-time filter, and the checker that re-verifies a plan "
        "certificate from its file.",
    ),
    Layer(
        "simulation",
        "Simulation",
        "Closed-loop Monte Carlo of the true nonlinear system, and one scenario's coverage validation against it.",
    ),
    Layer(
        "testing",
        "The conformance kit",
        "Contract and soundness checks and hypothesis strategies that any plugin author runs on their plugin.",
    ),
    Layer(
        "scenarios",
        "Scenarios",
        "Scenario files: the TOML data model and its validation, registered names, ``--set`` overrides, and the "
        "packaged reference scenario.",
    ),
    Layer("output", "Output", "Figures and files that are complete or not there at all."),
    Layer(
        "experiments",
        "Experiments",
        "The paper's experiments and the demo: one episode, the Fig. 4 campaign, the comparison of two "
        "components, Table I's timing, the task environment and the planner's training.",
    ),
    Layer("cli", "The command line", "``safeguard``: one thin command per module over the layers below."),
)

#: Modules at the top of the package, outside every layer, and what each may import: the public face (``__init__``:
#: the contract, the scenario files and the aliases), ``python -m`` (``__main__``: the command line), this map
#: (nothing: it must not depend on what it describes) and the deprecated aliases of the flat layout's module paths
#: (``_moved``: nothing by name; it imports the moved modules by computed name when an old path is used).
TOP_LEVEL: dict[str, tuple[str, ...]] = {
    "__init__": ("contract", "scenarios", "_moved"),
    "__main__": ("cli",),
    "layers": (),
    "_moved": (),
}
