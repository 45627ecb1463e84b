"""The paper's three figures, drawn with matplotlib's object API (``Figure``, Agg canvas).

No pyplot and no GUI backend: a figure is built, saved and dropped, so this works on a
headless robot, in worker processes and in tests. Each function takes plain data (a
:class:`~app.context_map.ContextMap`, per-room node counts, per-room vote statistics) and
returns the :class:`~matplotlib.figure.Figure`; :func:`save` writes it as PNG.

* :func:`context_map_figure` (Figure 2): every node of the map coloured by its normalised
  time of drive, the nodes each training room's measurements fall on outlined in the room's
  colour, the validation room's nodes starred.
* :func:`fitness_figure` (Figure 3): each behaviour's fitness in each room, with 95% Wilson
  intervals, the vote counts, and the paper's best and worst values as markers.
* :func:`behavior_map_figure` (Figure 4): the best behaviour of every node.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import BoundaryNorm, ListedColormap
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, Rectangle

from app.context_map import ContextMap
from app.experiment.summary import RoomStats
from app.learning import BestRule

#: Outline colours of rooms, in order (the paper's Figure 3: blue = 6x5, red = 2x3).
ROOM_COLOURS: tuple[str, ...] = ("#1f5fbf", "#d62728", "#2ca02c", "#9467bd", "#8c564b")
#: Colours of behaviour intensities 0..3 in Figure 4 (the paper: 1 light blue, 2 yellow).
BEHAVIOR_COLOURS: tuple[str, ...] = ("#253494", "#7fcdea", "#ffd92f", "#e6550d")
#: A node no vote has reached.
NO_VOTES_COLOUR = "#d9d9d9"
#: Pixels per inch of saved figures (figures are 6.4 x 6 inches: 640 x 600 px).
DPI = 100
FIGSIZE = (6.4, 6.0)


def _new_figure() -> Figure:
    fig = Figure(figsize=FIGSIZE, dpi=DPI)
    FigureCanvasAgg(fig)
    return fig


def save(fig: Figure, path: str | Path) -> Path:
    """Write ``fig`` as a PNG at :data:`DPI` (pixel positions match ``fig.axes[i].transData``)."""
    out = Path(path)
    fig.savefig(out, dpi=DPI, format="png")
    return out


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


def room_colour(rooms: Sequence[str], room: str) -> str:
    return ROOM_COLOURS[list(rooms).index(room) % len(ROOM_COLOURS)]


def _grid(ax: object, cm: ContextMap) -> None:
    ax.set_xticks(range(cm.cols))  # type: ignore[attr-defined]
    ax.set_yticks(range(cm.rows))  # type: ignore[attr-defined]
    ax.set_xlabel("map column")  # type: ignore[attr-defined]
    ax.set_ylabel("map row")  # type: ignore[attr-defined]


def _outline_rooms(
    ax: object,
    regions: Mapping[str, Counter],
    validation: Mapping[str, Counter] | None,
) -> list[object]:
    """Outline each room's nodes (rooms inset by different amounts, so shared nodes show both
    outlines), star the validation nodes; the legend handles."""
    handles: list[object] = []
    rooms = list(regions)
    for k, room in enumerate(rooms):
        colour = room_colour(rooms, room)
        inset = 0.06 + 0.12 * k
        size = 1 - 2 * inset
        for (r, c), _n in sorted(regions[room].items()):
            ax.add_patch(  # type: ignore[attr-defined]
                Rectangle(
                    (c - 0.5 + inset, r - 0.5 + inset),
                    size,
                    size,
                    fill=False,
                    edgecolor=colour,
                    linewidth=3.0,
                    linestyle="-" if k % 2 == 0 else "--",
                )
            )
        total = sum(regions[room].values())
        handles.append(
            Patch(
                facecolor="none",
                edgecolor=colour,
                linewidth=2.5,
                linestyle="-" if k % 2 == 0 else "--",
                label=f"{room} room: {_count(len(regions[room]), 'node')}, "
                f"{_count(total, 'measurement')}",
            )
        )
    for room, nodes in (validation or {}).items():
        rows = [r for r, _ in nodes]
        cols = [c for _, c in nodes]
        ax.scatter(  # type: ignore[attr-defined]
            cols, rows, marker="*", s=260, c="white", edgecolors="black", linewidths=1.2, zorder=5
        )
        handles.append(
            Line2D(
                [],
                [],
                marker="*",
                linestyle="none",
                markersize=14,
                markerfacecolor="white",
                markeredgecolor="black",
                label=f"{room} room (validation): {_count(sum(nodes.values()), 'attempt')}",
            )
        )
    return handles


def _legend_below(fig: Figure, ax: object, handles: list[object]) -> None:
    if handles:
        ax.legend(  # type: ignore[attr-defined]
            handles=handles,
            loc="upper center",
            bbox_to_anchor=(0.5, -0.1),
            ncol=1,
            fontsize=8.5,
            frameon=False,
        )


def context_map_figure(
    cm: ContextMap,
    regions: Mapping[str, Counter],
    *,
    validation: Mapping[str, Counter] | None = None,
    attribute: str = "time_of_drive",
    title: str = "Context map: normalised time of drive per node",
) -> Figure:
    """Figure 2: each node coloured by its ``attribute`` value (normalised, 0..1).

    ``regions`` maps each training room to the nodes its measurements fall on (with counts);
    ``validation`` the same for validation rooms (starred).
    """
    if attribute not in cm.attributes:
        raise ValueError(f"the map has no attribute {attribute!r} (it has {list(cm.attributes)})")
    values = cm.vectors[:, :, cm.attributes.index(attribute)]
    fig = _new_figure()
    ax = fig.add_axes((0.1, 0.3, 0.68, 0.62))
    cax = fig.add_axes((0.82, 0.3, 0.035, 0.62))
    image = ax.imshow(values, cmap="viridis", vmin=0.0, vmax=1.0, origin="upper")
    fig.colorbar(image, cax=cax, label=f"normalised {attribute.replace('_', ' ')} (0..1)")
    _grid(ax, cm)
    ax.set_title(title, fontsize=11)
    _legend_below(fig, ax, _outline_rooms(ax, regions, validation))
    return fig


def fitness_figure(
    stats: Sequence[RoomStats],
    *,
    paper: Mapping[str, Mapping[int, float]] | None = None,
    labels: Mapping[int, str] | None = None,
    title: str = "Fitness of each behaviour per room (positive votes / votes)",
) -> Figure:
    """Figure 3: grouped bars, one group per behaviour intensity, one bar per room.

    Bars show the fitness with its 95% Wilson interval and "wins/votes" above; ``paper``
    (room label -> {behaviour: fitness}) adds the paper's reported values as black markers.
    """
    if not stats:
        raise ValueError("fitness_figure needs at least one room")
    n_behaviors = len(stats[0].votes)
    rooms = [s.room for s in stats]
    fig = _new_figure()
    ax = fig.add_axes((0.11, 0.3, 0.85, 0.62))
    width = 0.8 / len(stats)
    x = np.arange(n_behaviors, dtype=np.float64)
    for k, s in enumerate(stats):
        pos = x - 0.4 + width * (k + 0.5)
        fit = np.array([np.nan if f is None else f for f in s.fitness])
        colour = room_colour(rooms, s.room)
        ax.bar(
            pos,
            np.nan_to_num(fit),
            width * 0.92,
            color=colour,
            alpha=0.85,
            label=f"{s.room} room ({s.voted} votes)",
        )
        for b in range(n_behaviors):
            ci = s.interval(b)
            if ci is None:
                ax.text(pos[b], 0.02, "no\nvotes", ha="center", va="bottom", fontsize=7)
                continue
            ax.errorbar(
                pos[b],
                fit[b],
                yerr=[[fit[b] - ci[0]], [ci[1] - fit[b]]],
                color="black",
                capsize=3,
                linewidth=1,
            )
            ax.text(
                pos[b],
                min(ci[1], 1.0) + 0.02,
                f"{s.wins[b]}/{s.votes[b]}",
                ha="center",
                va="bottom",
                fontsize=7,
            )
        for behavior, value in (paper or {}).get(s.room, {}).items():
            ax.plot(
                pos[behavior],
                value,
                marker="D",
                color="black",
                markersize=7,
                markerfacecolor="white",
                zorder=5,
            )
    handles, _ = ax.get_legend_handles_labels()
    handles.append(Line2D([], [], color="black", linewidth=1, label="95% Wilson interval"))
    if paper:
        handles.append(
            Line2D(
                [],
                [],
                marker="D",
                linestyle="none",
                color="black",
                markerfacecolor="white",
                label="the paper's reported value",
            )
        )
    names = labels or {}
    ax.set_xticks(x)
    ax.set_xticklabels([f"{b}\n{names[b]}" if b in names else str(b) for b in range(n_behaviors)])
    ax.set_xlabel("behaviour intensity")
    ax.set_ylabel("fitness (share of votes won)")
    ax.set_ylim(0, 1.15)
    ax.set_yticks(np.linspace(0, 1, 6))
    ax.axhline(0.5, color="grey", linewidth=0.8, linestyle=":")
    ax.set_title(title, fontsize=11)
    ax.legend(
        handles=handles,
        loc="upper center",
        bbox_to_anchor=(0.5, -0.16),
        ncol=2,
        fontsize=8.5,
        frameon=False,
    )
    return fig


def behavior_map_figure(
    cm: ContextMap,
    regions: Mapping[str, Counter] | None = None,
    *,
    validation: Mapping[str, Counter] | None = None,
    labels: Mapping[int, str] | None = None,
    title: str = "Best behaviour of every context (node)",
    best_rule: BestRule | None = None,
) -> Figure:
    """Figure 4: each node coloured by its best behaviour by ``best_rule`` (the strategy's
    own; see :meth:`ContextMap.best_behavior`), grey where no vote reached it."""
    best = cm.best_behavior_map(best_rule)
    n = cm.n_behaviors
    colours = [NO_VOTES_COLOUR, *BEHAVIOR_COLOURS[:n]]
    cmap = ListedColormap(colours)
    norm = BoundaryNorm(np.arange(-1.5, n, 1.0), cmap.N)
    fig = _new_figure()
    ax = fig.add_axes((0.1, 0.3, 0.8, 0.62))
    ax.imshow(best, cmap=cmap, norm=norm, origin="upper")
    for r in range(cm.rows):
        for c in range(cm.cols):
            if best[r, c] >= 0:
                ax.text(
                    c,
                    r,
                    str(best[r, c]),
                    ha="center",
                    va="center",
                    fontsize=8,
                    color="white" if best[r, c] in (0, 3) else "black",
                )
    _grid(ax, cm)
    ax.set_title(title, fontsize=11)
    names = labels or {}
    handles: list[object] = [
        Patch(
            facecolor=BEHAVIOR_COLOURS[b],
            label=f"intensity {b}" + (f" ({names[b]})" if b in names else ""),
        )
        for b in range(n)
    ]
    if np.any(best < 0):
        handles.append(Patch(facecolor=NO_VOTES_COLOUR, label="no votes"))
    handles += _outline_rooms(ax, regions or {}, validation)
    ax.legend(
        handles=handles,
        loc="upper center",
        bbox_to_anchor=(0.5, -0.1),
        ncol=2,
        fontsize=8,
        frameon=False,
    )
    return fig


__all__ = [
    "BEHAVIOR_COLOURS",
    "DPI",
    "NO_VOTES_COLOUR",
    "ROOM_COLOURS",
    "behavior_map_figure",
    "context_map_figure",
    "fitness_figure",
    "room_colour",
    "save",
]
