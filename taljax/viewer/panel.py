"""The viewer's GUI panel: driving controls (pause, step, layout, planner, MPPI settings),
the chase-camera toggle, live uPlot plots (|roll|, |pitch|, speed, planning rate, best cost)
and the timeline slider that scrubs through every recorded tick.

A mixin of :class:`taljax.viewer.scene.Viewer` (which provides ``server``, ``draw_frame``,
``set_chase`` and ``release_chase``); GUI widgets only, no scene geometry.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np

from taljax.viewer.timeline import KEEP, Timeline

PLOT_HZ = 2.0       # plots are resent at most this often (wall time): each resend is the whole series
# (title, series keys, colours): one chart each, sharing the time axis (s).
PLOTS = (("|roll|, |pitch| (deg)", ("roll", "pitch"), ("#e8590c", "#1c7ed6")),
         ("speed (m/s)", ("speed",), ("#2f9e44",)),
         ("planning rate (Hz)", ("plan_hz",), ("#7048e8",)),
         ("best cost", ("best_cost",), ("#c92a2a",)))
# The cursor is a spike series on a scale of its own: 0 everywhere (below its range, so
# clipped away) and 1 at the shown tick, drawn as a vertical line there.
_CURSOR_SCALE = {"auto": False, "range": (0.5, 1.0)}


class Panel:
    """GUI state and widgets; ``gui`` maps names to viser handles."""

    server: Any
    gui: dict[str, Any]

    def _panel_init(self, controls: bool) -> None:
        g = self.server.gui
        self.gui["status"] = g.add_markdown("**taljax**: waiting")
        self.gui["chase"] = g.add_checkbox("Chase camera", True, hint="Follow the robot; untick to move freely")
        self.gui["chase"].on_update(lambda _: self._toggle_chase())
        self.timeline: Timeline | None = None
        self._draw_lock = threading.RLock()
        self._following = False
        self._scrubbed = False
        self._last_plot = -1.0
        self.frame_hook = None     # called with the tick index after each drawn tick (the bag's predictions)
        self._step_requested = threading.Event()
        self._restart_requested = threading.Event()
        if controls:
            self._controls()

    def _controls(self) -> None:
        g = self.server.gui
        self.gui["pause"] = g.add_checkbox("Pause", False)
        self.gui["step"] = g.add_button("Step (when paused)")
        self.gui["show_rollouts"] = g.add_checkbox("Show rollouts", True)
        self.gui["best_n"] = g.add_slider("Rollouts shown (best N)", 10, KEEP, 10, min(KEEP, 400))
        with g.add_folder("Planner", expand_by_default=False):
            self.gui["seed"] = g.add_number("Rock layout (seed)", 1000, min=0, step=1)
            self.gui["new_layout"] = g.add_button("New layout")
            from taljax.planners import SHIPPED

            self.gui["planner"] = g.add_dropdown("Planner", SHIPPED, initial_value="tal")
            self.gui["preset"] = g.add_dropdown("TAL preset", ("fast", "reference"), initial_value="fast")
            self.gui["samples"] = g.add_slider("MPPI samples", 50, 2000, 50, 400)
            self.gui["temperature"] = g.add_slider("MPPI temperature", 0.01, 1.0, 0.01, 0.1)
            self.gui["noise_throttle"] = g.add_slider("Noise: throttle", 0.0, 1.0, 0.05, 0.2)
            self.gui["noise_steering"] = g.add_slider("Noise: steering", 0.0, 1.0, 0.05, 0.5)
        self.gui["step"].on_click(lambda _: self.request_step())
        self.gui["new_layout"].on_click(lambda _: self._restart_requested.set())
        self.gui["show_rollouts"].on_update(lambda _: self._toggle_rollouts())

    # -- GUI state for the loop that drives the robot
    def settings(self) -> dict[str, Any]:
        """What the GUI asks for (planner, preset, MPPI settings, seed)."""
        g = self.gui
        return {"planner": g["planner"].value, "preset": g["preset"].value, "samples": int(g["samples"].value),
                "temperature": float(g["temperature"].value),
                "noise_sigma": (float(g["noise_throttle"].value), float(g["noise_steering"].value)),
                "seed": int(g["seed"].value)}

    def paused(self) -> bool:
        return "pause" in self.gui and bool(self.gui["pause"].value)

    def wait_if_paused(self, poll: float = 0.05) -> None:
        """Block while "Pause" is ticked, letting one tick through per "Step" press."""
        if not self.paused():
            return
        self.held += 1
        while self.gui["pause"].value and not self._restart_requested.is_set():
            if self._step_requested.wait(poll):
                self._step_requested.clear()
                return

    def request_step(self) -> None:
        """What "Step" does: let one paused tick through (nothing when not paused, so a
        press while driving is not held over to the next pause)."""
        if self.paused():
            self._step_requested.set()

    def restart_requested(self) -> bool:
        if "new_layout" not in self.gui or not self._restart_requested.is_set():
            return False
        self._restart_requested.clear()
        return True

    def status(self, text: str) -> None:
        self.gui["status"].content = text

    def rollouts_on(self) -> bool:
        return "show_rollouts" not in self.gui or bool(self.gui["show_rollouts"].value)

    def chase_on(self) -> bool:
        return "chase" not in self.gui or bool(self.gui["chase"].value)

    def _toggle_rollouts(self) -> None:
        vis = self.rollouts_on()
        for h in self._plan_handles.values():
            h.visible = vis

    def _toggle_chase(self) -> None:
        if self.chase_on():
            self.set_chase(*self._chase)
        else:
            self.release_chase()

    # -- timeline and plots
    def attach(self, timeline: Timeline, plots: bool | tuple[str, ...] = True) -> None:
        """Show ``timeline`` (an episode or a bag, growing or complete): a slider over its
        ticks and its charts (``plots``: all, none, or those titles of :data:`PLOTS`).
        Replaces an earlier one."""
        g = self.server.gui
        self.timeline = timeline
        if "timeline" not in self.gui:
            self.gui["timeline"] = g.add_slider("Timeline (tick)", 0, 1, 1, 0,
                                                hint="Drag back to replay a tick; at the end it follows live")
            self.gui["timeline"].on_update(lambda _: self._on_scrub())
        if plots and "plots" not in self.gui:
            self.gui["plots"] = {}
            with g.add_folder("Plots"):
                for title, keys, colors in PLOTS:
                    if plots is True or title in plots:
                        self.gui["plots"][title] = self._add_plot(title, keys, colors)
        self._following = True
        self.gui["timeline"].max = max(1, len(timeline) - 1)
        self.gui["timeline"].value = max(0, len(timeline) - 1)
        self._following = False

    def _add_plot(self, title: str, keys, colors):
        series = ({"label": "t (s)"},) + tuple({"label": k, "stroke": c, "width": 1.5} for k, c in zip(keys, colors))
        series += ({"label": "now", "stroke": "#000000", "width": 1.5, "scale": "cursor"},)
        data = tuple(np.zeros(2) for _ in series)
        return self.server.gui.add_uplot(data, series, title=title, aspect=2.2,
                                         scales={"x": {"time": False}, "cursor": _CURSOR_SCALE},
                                         legend={"show": False})

    def live(self) -> bool:
        """Whether the slider is at the newest tick (the view follows the episode)."""
        h = self.gui.get("timeline")
        return h is None or self.timeline is None or int(h.value) >= len(self.timeline) - 1

    def follow(self, draw: bool) -> None:
        """After a tick was appended to the attached timeline: grow the slider (and follow
        it when at the end); with ``draw``, redraw the newest tick and the plots (at most
        ``PLOT_HZ``). A scrubbed-back view stays where the user put it."""
        tl, h = self.timeline, self.gui.get("timeline")
        n = len(tl)
        if h is None or n == 0:
            return
        was_live = int(h.value) >= int(h.max) or n <= 2
        with self._draw_lock:
            self._following = True
            h.max = max(1, n - 1)
            if was_live:
                h.value = n - 1
            self._following = False
            if draw and was_live:
                self._draw(n - 1)
        now = time.perf_counter()
        if draw and (now - self._last_plot >= 1.0 / PLOT_HZ or self.paused()):
            self._last_plot = now
            self.update_plots(int(h.value))

    def show_tick(self, i: int) -> None:
        """Draw tick ``i`` of the attached timeline (scene and the plots' cursor)."""
        if self.timeline is None or len(self.timeline) == 0:
            return
        i = int(np.clip(i, 0, len(self.timeline) - 1))
        with self._draw_lock:
            self._draw(i)
            self.update_plots(i)

    def _draw(self, i: int) -> None:
        self.draw_frame(self.timeline, i)
        if self.frame_hook is not None:
            self.frame_hook(i)

    def seek(self, i: int) -> None:
        """Move the slider to tick ``i`` and draw it (what a player does; not a scrub)."""
        self._following = True
        self.gui["timeline"].value = int(i)
        self._following = False
        self.show_tick(i)

    def scrubbed(self) -> bool:
        """Whether the user moved the slider since the last call."""
        s, self._scrubbed = self._scrubbed, False
        return s

    def _on_scrub(self) -> None:
        if not self._following:
            self._scrubbed = True
            self.show_tick(int(self.gui["timeline"].value))

    def update_plots(self, cursor: int) -> None:
        """Resend every chart's series with the cursor at tick ``cursor``."""
        if "plots" not in self.gui or self.timeline is None or len(self.timeline) < 2:
            return
        s = self.timeline.series()
        spike = np.zeros(len(s["t"]))
        spike[min(cursor, len(spike) - 1)] = 1.0
        for title, keys, _ in PLOTS:
            handle = self.gui["plots"].get(title)
            if handle is None:
                continue
            ys = tuple(np.nan_to_num(s[k], nan=0.0, posinf=0.0, neginf=0.0) for k in keys)
            handle.data = (s["t"],) + ys + (spike,)
