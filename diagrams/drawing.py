"""A picture of a diagram's systems and their named ports, drawn with matplotlib.

Drake draws diagrams with Graphviz (``GetGraphvizString``), which needs the ``dot`` program;
this draws the same connections without it: one box per system of the diagram (subdiagrams
as one box), its input ports on the left edge and its output ports on the right, an arrow per
connection, and the ports the diagram exports as its own in blue. Systems are placed in
columns by their distance from the systems that feed them (feedback connections, drawn dashed
in red, do not count), so a notebook shows how an episode is wired at a glance.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from pydrake.systems.framework import Diagram

BOX_WIDTH = 2.4
"""Width of a system's box, in drawing units."""
PORT_STEP = 0.32
"""Vertical spacing of ports, in drawing units."""
COLUMN_STEP = 4.2
"""Horizontal spacing of the columns, in drawing units."""
ROW_GAP = 0.5
"""Vertical gap between boxes in a column, in drawing units."""


def _columns(systems: Sequence, edges: set[tuple[int, int]]) -> tuple[list[int], set]:
    """A column per system (longest feed-forward path from a source) and the back edges
    (feedback) that a depth-first search finds."""
    n = len(systems)
    children: dict[int, list[int]] = {i: [] for i in range(n)}
    for a, b in edges:
        children[a].append(b)
    state = [0] * n  # 0 new, 1 on the stack, 2 done
    back: set[tuple[int, int]] = set()
    order: list[int] = []

    def visit(i: int) -> None:
        state[i] = 1
        for j in sorted(children[i]):
            if state[j] == 1:
                back.add((i, j))
            elif state[j] == 0:
                visit(j)
        state[i] = 2
        order.append(i)

    indegree = [0] * n
    for _, b in edges:
        indegree[b] += 1
    for i in sorted(range(n), key=lambda k: (indegree[k], k)):
        if state[i] == 0:
            visit(i)
    column = [0] * n
    for i in reversed(order):  # topological order of the forward edges
        for j in children[i]:
            if (i, j) not in back:
                column[j] = max(column[j], column[i] + 1)
    return column, back


def plot_diagram(diagram: Diagram, path: str | Path | None = None, *, title: str = ""):
    """Draw ``diagram``'s systems, ports and connections; save to ``path`` if given and return
    the matplotlib figure."""
    import matplotlib.pyplot as plt
    from matplotlib.patches import FancyArrowPatch, Rectangle

    systems = list(diagram.GetSystems())
    index = {id(s): k for k, s in enumerate(systems)}
    links = [
        (index[id(src)], int(out), index[id(dst)], int(inp))
        for (dst, inp), (src, out) in diagram.connection_map().items()
    ]
    # The diagram's own (exported) ports: (side, system, port index) drawn in blue.
    exported = set()
    for i in range(diagram.num_input_ports()):
        for system, port in diagram.GetInputPortLocators(diagram.get_input_port(i).get_index()):
            exported.add(("in", index[id(system)], int(port)))
    for i in range(diagram.num_output_ports()):
        system, port = diagram.get_output_port_locator(diagram.get_output_port(i).get_index())
        exported.add(("out", index[id(system)], int(port)))
    column, back = _columns(systems, {(a, b) for a, _, b, _ in links})
    height = [max(s.num_input_ports(), s.num_output_ports(), 1) * PORT_STEP + 0.5 for s in systems]
    x, y = [0.0] * len(systems), [0.0] * len(systems)
    for c in sorted(set(column)):
        members = [k for k in range(len(systems)) if column[k] == c]
        top = 0.0
        for k in members:
            x[k], y[k] = c * COLUMN_STEP, top
            top -= height[k] + ROW_GAP

    def port_xy(k: int, side: str, i: int) -> tuple[float, float]:
        px = x[k] + (0.0 if side == "in" else BOX_WIDTH)
        return px, y[k] - 0.45 - i * PORT_STEP

    span_x = (max(column) + 1) * COLUMN_STEP
    span_y = max(
        sum(height[k] + ROW_GAP for k in range(len(systems)) if column[k] == c) for c in set(column)
    )
    fig, ax = plt.subplots(figsize=(max(6.0, 1.9 * span_x / 2.2), max(3.0, 1.1 * span_y)))
    for k, system in enumerate(systems):
        kind = "diagram" if isinstance(system, Diagram) else "leaf"
        ax.add_patch(
            Rectangle(
                (x[k], y[k] - height[k]),
                BOX_WIDTH,
                height[k],
                facecolor="#dbe9f6" if kind == "diagram" else "#f4f4f4",
                edgecolor="0.3",
            )
        )
        ax.text(
            x[k] + BOX_WIDTH / 2,
            y[k] - 0.18,
            system.get_name(),
            ha="center",
            va="center",
            fontsize=8,
            fontweight="bold",
        )
        for i in range(system.num_input_ports()):
            px, py = port_xy(k, "in", i)
            outer = ("in", k, i) in exported
            ax.text(
                px + 0.06,
                py,
                ("▶ " if outer else "") + system.get_input_port(i).get_name(),
                fontsize=6,
                va="center",
                color="tab:blue" if outer else "black",
            )
        for i in range(system.num_output_ports()):
            px, py = port_xy(k, "out", i)
            outer = ("out", k, i) in exported
            ax.text(
                px - 0.06,
                py,
                system.get_output_port(i).get_name() + (" ▶" if outer else ""),
                fontsize=6,
                va="center",
                ha="right",
                color="tab:blue" if outer else "black",
            )
    for a, out, b, inp in links:
        start, end = port_xy(a, "out", out), port_xy(b, "in", inp)
        feedback = (a, b) in back or column[b] <= column[a]
        ax.add_patch(
            FancyArrowPatch(
                start,
                end,
                arrowstyle="-|>",
                mutation_scale=8,
                linewidth=0.7,
                color="tab:red" if feedback else "0.25",
                linestyle="--" if feedback else "-",
                connectionstyle="arc3,rad=-0.25" if feedback else "arc3,rad=0.0",
            )
        )
    ax.set_xlim(-0.5, span_x)
    ax.set_ylim(-span_y - 0.2, 0.4)
    ax.set_axis_off()
    if title:
        ax.set_title(title)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=120)
    return fig
