"""The dataflow graph as data: which stages run and which upstream output feeds each input port.

A graph file (TOML) gives each stage's input ports the ``stage/output`` they take::

    capture = {}                          # a source: no inputs
    denoise.frame = "capture/frame"
    register.frame = "denoise/frame"

A stage outside the built-in registry (``stages.registry``), or another implementation of a built-in one
(A/B), is named by ``module:Class``: ``sharpen = { impl = "sharpen:Sharpen", frame = "denoise/frame" }``.
``base = "default"`` starts from the default graph (``pipeline/default.toml``), so a file says only what
differs; ``splice = "stage/output"`` puts a stage into that edge (it takes the edge, and every port that took
it takes the new stage's stream output instead): ``sharpen = { impl = "sharpen:Sharpen", splice =
"denoise/frame" }``. Stages start in topological order; the runtime knows stages only through this.
"""
from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline.errors import UserError
from pipeline.keys import check_chunk
from pipeline.stage import Input, Stage

DEFAULT = Path(__file__).with_name("default.toml")
RESERVED = {"impl", "splice"}


@dataclass(frozen=True)
class Node:
    """One stage of a graph: its name (its key space), implementation and wired input ports."""

    name: str
    impl: str
    cls: type[Stage]
    inputs: tuple[Input, ...]

    def wiring(self) -> list[str]:
        """``port=stage/output`` items (what ``flapstitch stage --input`` takes)."""
        return [f"{i.name}={i.stage}/{i.output}" for i in self.inputs]


@dataclass(frozen=True)
class Graph:
    nodes: tuple[Node, ...]  # in topological order
    origin: str = "default"

    def __getitem__(self, name: str) -> Node:
        for node in self.nodes:
            if node.name == name:
                return node
        raise UserError(f"no stage {name!r} in the graph ({self.origin}); stages are {', '.join(self.names)}")

    def __contains__(self, name: object) -> bool:
        return any(n.name == name for n in self.nodes)

    @property
    def names(self) -> list[str]:
        return [n.name for n in self.nodes]

    @property
    def sources(self) -> list[Node]:
        return [n for n in self.nodes if not n.inputs]

    @property
    def sinks(self) -> list[Node]:
        """The stages whose stream output no stage takes: the run has ended when they have."""
        taken = {i.stage for n in self.nodes for i in n.inputs}
        return [n for n in self.nodes if n.inputs and n.name not in taken]

    def consumers(self, stage: str, output: str) -> list[str]:
        return [n.name for n in self.nodes for i in n.inputs if (i.stage, i.output) == (stage, output)]

    def with_impl(self, name: str, impl: str, folder: Path | None = None) -> "Graph":
        """The same graph with stage ``name`` implemented by ``impl`` (``module:Class``), same wiring."""
        doc = self.to_doc()
        doc[self[name].name] = dict(doc[name], impl=impl)
        return build(doc, f"{self.origin} with {name}.impl={impl}", folder)

    def to_doc(self) -> dict[str, dict[str, str]]:
        """The graph as a complete document (no base, no splice): what a recording keeps."""
        return {n.name: {"impl": n.impl, **{i.name: f"{i.stage}/{i.output}" for i in n.inputs}} for n in self.nodes}

    def dump(self) -> str:
        """The graph as TOML text."""
        lines = []
        for name, table in self.to_doc().items():
            items = ", ".join(f'{k} = "{v}"' for k, v in table.items())
            lines.append(f"{name} = {{ {items} }}")
        return "\n".join(lines) + "\n"


def _read(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise UserError(f"graph file {path} does not exist; see {DEFAULT} for the default graph")
    try:
        return tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise UserError(f"graph file {path} is not valid TOML: {exc}") from None


def load(file: str | Path | None = None) -> Graph:
    """The graph of ``file`` (None: the default graph)."""
    path = Path(file) if file is not None else DEFAULT
    return parse(_read(path), str(path), path.resolve().parent)


def parse(doc: dict[str, Any], origin: str, folder: Path | None = None) -> Graph:
    """A graph from a parsed document (a graph file, a launch file's ``[graph]`` table, a recording's);
    an implementation in a ``.py`` file is found relative to ``folder`` (the graph file's)."""
    doc = dict(doc)
    base = doc.pop("base", None)
    if base is not None:
        if base != "default":
            raise UserError(f"graph {origin}: base = {base!r}; the only base is \"default\"")
        merged = {k: dict(v) for k, v in _read(DEFAULT).items()}
        for name, table in doc.items():
            if isinstance(table, dict) and name in merged:
                merged[name].update(table)
            else:
                merged[name] = table
        doc = merged
    return build(doc, origin, folder)


def _wire(origin: str, where: str, value: Any) -> tuple[str, str]:
    if not isinstance(value, str) or value.count("/") != 1 or not all(value.split("/")):
        raise UserError(f"graph {origin}: {where} = {value!r}: give the upstream \"stage/output\", "
                        "e.g. \"denoise/frame\"")
    stage, output = value.split("/")
    return stage, output


def build(doc: dict[str, Any], origin: str, folder: Path | None = None) -> Graph:
    """Check every stage, port and wire of ``doc`` and sort the stages topologically."""
    from stages.registry import STAGES, load as load_stage
    tables: dict[str, dict[str, Any]] = {}
    for name, table in doc.items():
        if not isinstance(table, dict):
            raise UserError(f"graph {origin}: {name} = {table!r}: a stage is a table of its input ports, e.g. "
                            f"{name}.frame = \"denoise/frame\" (a source: {name} = {{}})")
        tables[name] = dict(table)
    classes: dict[str, tuple[type[Stage], str]] = {}
    for name, table in tables.items():
        check_chunk("graph stage name", name)
        impl = table.get("impl", name)
        if not isinstance(impl, str) or (":" not in impl and impl not in STAGES):
            raise UserError(f"graph {origin}: unknown stage {name!r}; built-in stages are {', '.join(STAGES)}, "
                            f"or name its implementation: {name}.impl = \"module:Class\"")
        module, _, attr = impl.rpartition(":")
        if module.endswith(".py") and folder is not None and not Path(module).is_absolute():
            impl = f"{(folder / module).resolve()}:{attr}"  # stage processes run anywhere
        try:
            classes[name] = load_stage(impl)
        except UserError as exc:
            raise UserError(f"graph {origin}: stage {name}: {exc}") from None
    for name, table in tables.items():  # splices first: they rewire the ports of others
        if "splice" not in table:
            continue
        cls = classes[name][0]
        stage, output = _wire(origin, f"{name}.splice", table.pop("splice"))
        if len(cls.inputs) != 1:
            raise UserError(f"graph {origin}: {name}.splice: only a stage with one input port can be spliced "
                            f"into an edge ({name} has {len(cls.inputs)})")
        for other, t in tables.items():
            for port, value in list(t.items()):
                if other != name and port not in RESERVED and value == f"{stage}/{output}" and \
                        classes[other][0].inputs.get(port) is cls.outputs.get(cls.stream_output):
                    t[port] = f"{name}/{cls.stream_output}"
        table[next(iter(cls.inputs))] = f"{stage}/{output}"
    wired: dict[str, tuple[Input, ...]] = {}
    for name, table in tables.items():
        cls = classes[name][0]
        ports = {k: v for k, v in table.items() if k not in RESERVED}
        for port in ports:
            if port not in cls.inputs:
                have = ", ".join(cls.inputs) or "none: it is a source"
                raise UserError(f"graph {origin}: {name} has no input port {port!r} (its ports: {have})")
        inputs = []
        for port, typ in cls.inputs.items():
            if port not in ports:
                raise UserError(f"graph {origin}: {name}.{port} is not wired; give {name}.{port} = \"stage/output\"")
            stage, output = _wire(origin, f"{name}.{port}", ports[port])
            if stage not in classes:
                raise UserError(f"graph {origin}: {name}.{port} = \"{stage}/{output}\": no stage {stage!r} in the "
                                f"graph (stages: {', '.join(tables)})")
            up = classes[stage][0]
            if output not in up.outputs:
                raise UserError(f"graph {origin}: {name}.{port} = \"{stage}/{output}\": {stage} has no output "
                                f"{output!r} (its outputs: {', '.join(up.outputs) or 'none'})")
            if up.outputs[output] is not typ:
                raise UserError(f"graph {origin}: {name}.{port} takes {typ.__name__}, but {stage}/{output} is "
                                f"{up.outputs[output].__name__}")
            inputs.append(Input(port, stage, output, typ))
        wired[name] = tuple(inputs)
    order = _topological(wired, origin)
    if not any(not wired[n] for n in order):
        raise UserError(f"graph {origin} has no source (a stage without inputs)")
    return Graph(tuple(Node(n, classes[n][1], classes[n][0], wired[n]) for n in order), origin)


def _topological(wired: dict[str, tuple[Input, ...]], origin: str) -> list[str]:
    """Kahn's algorithm, the sources first, ties in file order; a cycle is named."""
    order: list[str] = []
    left = dict(wired)
    while left:
        ready = sorted((n for n, ins in left.items() if all(i.stage in order for i in ins)), key=lambda n: bool(left[n]))
        if not ready:
            raise UserError(f"graph {origin} has a cycle: {' -> '.join(_cycle(left))}")
        order.append(ready[0])
        del left[ready[0]]
    return order


def _cycle(left: dict[str, tuple[Input, ...]]) -> list[str]:
    """One cycle among stages none of which can start: follow inputs until a stage repeats."""
    path = [next(iter(left))]
    while True:
        nxt = next(i.stage for i in left[path[-1]] if i.stage in left)
        if nxt in path:
            cycle = path[path.index(nxt):] + [nxt]
            return list(reversed(cycle))
        path.append(nxt)


def node_of(name: str, impl: str | None = None, wiring: list[str] | None = None) -> Node:
    """One stage process's node (``flapstitch stage NAME [--impl module:Class] [--input port=stage/output]``):
    without ``--input``, the default graph's wiring of ``NAME``. ``NAME`` may be a ``module:Class`` itself
    (the node is then named after the class)."""
    from stages.registry import load as load_stage
    cls, impl = load_stage(impl or name)
    if ":" in name:
        name = cls.name
    if not wiring:
        default = load()
        if not cls.inputs:
            return Node(name, impl, cls, ())
        if name in default and set(default[name].cls.inputs) == set(cls.inputs):
            return Node(name, impl, cls, default[name].inputs)
        raise UserError(f"stage {name}: wire its input ports with --input PORT=stage/output "
                        f"(ports: {', '.join(cls.inputs)})")
    doc: dict[str, str] = {}
    for item in wiring:
        port, sep, value = item.partition("=")
        if not sep:
            raise UserError(f"--input {item!r} is not of the form PORT=stage/output (e.g. frame=denoise/frame)")
        doc[port] = value
    inputs = []
    for port in doc:
        if port not in cls.inputs:
            raise UserError(f"--input {port}=...: {name} has no input port {port!r} (its ports: "
                            f"{', '.join(cls.inputs) or 'none'})")
    for port, typ in cls.inputs.items():
        if port not in doc:
            raise UserError(f"stage {name}: input port {port} is not wired; give --input {port}=stage/output")
        stage, output = _wire("--input", port, doc[port])
        inputs.append(Input(port, stage, output, typ))
    return Node(name, impl, cls, tuple(inputs))


def lean_skip(graph: Graph) -> tuple[str, ...]:
    """What ``--record lean`` leaves out: the image streams between the source and the sinks (replay
    regenerates them), as key suffixes ``/stage/output``."""
    ends = {n.name for n in graph.sources} | {n.name for n in graph.sinks}
    return tuple(f"/{n.name}/{n.cls.stream_output}" for n in graph.nodes
                 if n.name not in ends and "image" in n.cls.outputs[n.cls.stream_output].__struct_fields__)
