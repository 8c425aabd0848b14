"""The gallery's pictures in layers, so that the page's run toggles can hide a run: one figure of the
scene (`fmae_eval.viz.scenes.scene_panel`, as `fmae viz` draws it), saved as a PNG per layer with every
other layer's artists hidden: the map (lanes, agents, the focal track, frame and scale bar, on white),
one transparent PNG per run (its modes and their end dots, by the artists' gids `top:`, `mode:`,
`end:` RUN, or a multi-agent run's joint worlds, `world:` / `best:` RUN:K) and a transparent top layer with the ground truth (gids `truth`, `truth-end`), so stacked
in that order they are the figure itself, the ground truth above the forecasts.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from fmae_eval.viz.data import Scene
from fmae_eval.viz.output import figure_bytes

if TYPE_CHECKING:
    from matplotlib.artist import Artist
    from matplotlib.figure import Figure

RUN_GIDS = ("top", "mode", "end")
WORLD_GIDS = ("world", "best")
TRUTH_GIDS = ("truth", "truth-end")


@dataclass(frozen=True)
class Layers:
    """A gallery picture: the map's PNG, each run's transparent PNG (in the scene's forecast order) and
    the ground truth's (None without one)."""
    base: bytes
    runs: tuple[tuple[str, bytes], ...]
    truth: bytes | None


def _layer_of(artist: "Artist") -> str:
    """'truth', 'run:NAME' or 'base' from the artist's gid."""
    gid = artist.get_gid() or ""
    if gid in TRUTH_GIDS:
        return "truth"
    kind, _, name = gid.partition(":")
    if kind in WORLD_GIDS:  # a multi-agent run's joint world: world:RUN:K, best:RUN:K
        name = name.rpartition(":")[0]
    return f"run:{name}" if kind in (*RUN_GIDS, *WORLD_GIDS) and name else "base"


def _artists(fig: "Figure") -> list["Artist"]:
    out: list[Artist] = []
    for ax in fig.axes:
        out.extend(ax.get_children())
    return out


def layered_png(scene: Scene, runs: Sequence[str], size_in: float, colors: Mapping[str, str],
                dpi: int) -> Layers:
    """The scene's picture as layers (module docstring), all of one size and placement."""
    from fmae_eval.viz.scenes import scene_panel  # lazy: matplotlib: only when a report is written

    fig = scene_panel(scene, runs, size_in, colors, run_worlds=True)  # one colour per run in the page
    fig.canvas.draw()  # place the axes once, then keep them where they are for every layer
    fig.set_layout_engine("none")
    artists = [(a, _layer_of(a), a.get_visible()) for a in _artists(fig)]
    patches = [fig.patch, *(ax.patch for ax in fig.axes)]

    def save(layer: str) -> bytes:
        for artist, kind, visible in artists:
            artist.set_visible(visible and kind == layer)
        for patch in patches:
            patch.set_visible(layer == "base")
        return figure_bytes(fig, "png", dpi=dpi)

    names = [f.run for f in scene.forecasts]
    truth = save("truth") if scene.future is not None else None
    return Layers(save("base"), tuple((run, save(f"run:{run}")) for run in names), truth)
