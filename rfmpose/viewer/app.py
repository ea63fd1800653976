"""The viewer's state and controls: which frame and object are shown, the failure filter, play.

:class:`ViewerApp` puts a :class:`~rfmpose.viewer.loading.RunView` into a running viser server:
the panel (run summary, legend, frame slider and play button for tracks, the object list with
the failures first, the candidates' ranking), and the scene (:class:`~rfmpose.viewer.scene.SceneDrawer`)
redrawn when a control changes.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np

from rfmpose.viewer.loading import ObjectView, RunView, candidate_modes
from rfmpose.viewer.safety import html_text, markdown_text
from rfmpose.viewer.scene import (AXIS_COLORS, ESTIMATE_COLOR, FAILURE_COLOR, LOST_COLOR, REINIT_COLOR,
                                  TRUTH_COLOR, SceneDrawer, object_label, rgb_hex)

#: The scene's up direction: −y of the camera frame.
UP = (0.0, -1.0, 0.0)
LIST_MODES = ("failures first", "failures only", "in order")
#: Most entries of a list of failures.
MAX_LISTED = 200
SCORE_NAMES = {"value": "the critic's value (V_rot / V_trans)", "scorer": "the scorer's score (s_rot / s_trans)",
               "box_fit": "the box-fit score",
               "oracle": "minus the true error (oracle)", None: "no score (every candidate kept)"}


def _swatch(color: tuple[int, int, int], text: str, shape: str = "■") -> str:
    return f'<span style="color:{rgb_hex(color)};font-size:1.1em">{shape}</span> {text}'


def legend_html(view: RunView) -> str:
    """The colour legend of the panel."""
    rows = [_swatch(TRUTH_COLOR, "true box"), _swatch(ESTIMATE_COLOR, "estimated box"),
            _swatch(FAILURE_COLOR, "estimate over the failure thresholds"),
            " ".join(_swatch(c, n, "━") for c, n in zip(AXIS_COLORS, "xyz")) + " box axes / aggregate (thick)",
            "object clouds: one colour each; depth: grey by distance (colour where the world has it)"]
    if view.kind != "track":
        score = SCORE_NAMES.get(view.score_kind) or html_text(view.score_kind)  # from the run: text only
        rows += ['candidates: <span style="background:linear-gradient(90deg,#440154,#3b528b,#21918c,'
                 '#5ec962,#fde725);color:white;padding:0 6px">worst → best</span> by ' + score,
                 "thick: kept (top ρ), thin and faded: dropped; dots: axis tips (x/y/z), a cluster per mode",
                 "mode map: the candidates placed so that distances ≈ rotation angles; filled: kept, "
                 "hollow: dropped, ★: the aggregate"]
    else:
        rows += ["lines: estimated trajectories", _swatch(LOST_COLOR, "lost", "●"),
                 _swatch(REINIT_COLOR, "re-initialised", "●")]
    return '<div style="font-size:0.82em;line-height:1.5;padding:0 4px">' + "<br>".join(rows) + "</div>"


def panel_markdown(view: RunView) -> str:
    """The run's title, summary and notes; the title and notes quote the run, as literal text."""
    notes = (f"*{markdown_text(n)}*" for n in view.notes)
    return "\n\n".join([f"**{markdown_text(view.title)}**", *view.summary, *notes])


def badness(obj: ObjectView, max_rot_err: float, max_trans_err: float) -> float:
    """The larger of an object's two errors relative to its threshold (−1 without ground truth)."""
    if obj.rot_err is None or obj.trans_err is None:
        return -1.0
    return max(obj.rot_err / max_rot_err, obj.trans_err / max_trans_err)


def ordered_objects(objects: list[ObjectView], mode: str, max_rot_err: float,
                    max_trans_err: float) -> list[ObjectView]:
    """Objects as the list shows them: ``failures first`` (worst first, then the rest in order),
    ``failures only`` or ``in order``."""
    if mode == "in order":
        return list(objects)
    failed = sorted((o for o in objects if o.failed(max_rot_err, max_trans_err)),
                    key=lambda o: -badness(o, max_rot_err, max_trans_err))
    if mode == "failures only":
        return failed
    return failed + [o for o in objects if not o.failed(max_rot_err, max_trans_err)]


def candidates_text(obj: ObjectView, view: RunView, rank_by: str) -> str:
    """Markdown about the selected object's candidates: K, kept, modes."""
    c = obj.candidates
    if c is None:
        return ""
    keep = c.keep_rot if rank_by == "rotation" else c.keep_trans
    modes = candidate_modes(c.R, obj.symmetric)
    sizes = " / ".join(f"{len(m)} ({int(keep[m].sum())} kept)" for m in modes[:4])
    more = f" / … ({len(modes) - 4} more)" if len(modes) > 4 else ""
    rho = f", ρ = {view.keep_ratio:g}" if view.keep_ratio is not None else ""
    return (f"**candidates**: K = {len(c.R)}, {int(keep.sum())} kept for the {rank_by}{rho}  \n"
            f"**modes** (45°{', about y' if obj.symmetric else ''}): {len(modes)}: {sizes}{more}")


def object_text(obj: ObjectView, max_rot_err: float, max_trans_err: float) -> str:
    """Markdown of the selected object: name, error, failure."""
    lines = [f"**{markdown_text(object_label(obj))}**"]
    if obj.rot_err is not None:
        verdict = "**failure**" if obj.failed(max_rot_err, max_trans_err) else "within"
        lines.append(f"{verdict} ({max_rot_err:g}° / {max_trans_err:g} cm)"
                     + (", y-symmetric: error about y ignored" if obj.symmetric else ""))
    return "  \n".join(lines)


def _extent(objects: list[ObjectView]) -> tuple[np.ndarray, np.ndarray]:
    """Corners ``(low, high)`` of the box around the objects' observed clouds (2nd to 98th
    percentile; the estimates' positions for objects without one): a wild estimate must not
    move the camera away."""
    points = [o.cloud if o.cloud is not None and len(o.cloud) else o.estimate.t[None] for o in objects]
    if not points:
        return np.array([-0.1, -0.1, 0.9]), np.array([0.1, 0.1, 1.1])
    cloud = np.concatenate(points).astype(np.float64)
    low, high = np.percentile(cloud, [2, 98], axis=0)
    return low, np.maximum(high, low + 0.05)


class ViewerApp:
    """The viewer of one run in a viser server.

    Args:
        view: The run.
        server: A running ``viser.ViserServer``.
        max_rot_err: Failure threshold (°).
        max_trans_err: Failure threshold (cm).
        frame: Frame to show first (default: the first, or that of the first object listed).
        object_index: Object to show first (its ``index``).
        look: ``frame`` (the camera takes in the frame) or ``object`` (close to the selected object).
    """

    def __init__(self, view: RunView, server: Any, max_rot_err: float = 10.0, max_trans_err: float = 5.0,
                 frame: int | None = None, object_index: int | None = None, look: str = "frame") -> None:
        self.view, self.server = view, server
        self.drawer = SceneDrawer(server)
        self.max_rot_err, self.max_trans_err = float(max_rot_err), float(max_trans_err)
        self.look = look
        self.frame_index, self.selected = 0, None
        self.rank_by = "rotation"
        self.playing = False
        self.player: threading.Thread | None = None
        self.lock = threading.RLock()
        # viser calls a control's update callbacks when the server sets its value too: the
        # viewer's own updates of its controls set this, and the callbacks then do nothing.
        self.muted = False
        self.options: dict[str, Any] = {}
        server.scene.set_up_direction("-y")
        # Nothing drawn here is lit by it, and processing it takes seconds in a browser without a
        # GPU (a headless one).
        server.scene.configure_environment_map(hdri=None)
        server.gui.configure_theme(control_width="large", show_share_button=False, show_logo=False)
        self._build_panel()
        self._start(frame, object_index)

    # -- panel ----------------------------------------------------------------------------------
    def _build_panel(self) -> None:
        gui, view = self.server.gui, self.view
        gui.add_markdown(panel_markdown(view))
        if view.kind == "track":
            self._build_track_controls()
        elif len(view.frames) > 1:
            self.frame_slider = gui.add_slider("frame", 0, len(view.frames) - 1, 1, 0)
            self.frame_slider.on_update(lambda _: self._on_frame(int(self.frame_slider.value)))
        self._build_object_controls()
        self.look_buttons = gui.add_button_group("camera", ("whole frame", "selected object"))
        self.look_buttons.on_click(lambda event: self._on_look(event))
        with gui.add_folder("Legend"):
            gui.add_html(legend_html(view))

    def _build_object_controls(self) -> None:
        gui = self.server.gui
        errors = self.view.has_errors()  # without ground truth there are no failures to list
        with gui.add_folder("Objects and failures" if errors else "Objects"):
            first = LIST_MODES[0] if errors else "in order"
            self.list_mode = gui.add_dropdown("list", LIST_MODES, initial_value=first, visible=errors)
            self.rot_threshold = gui.add_number("failure over (°)", self.max_rot_err, min=0.0, step=0.5,
                                                visible=errors)
            self.trans_threshold = gui.add_number("failure over (cm)", self.max_trans_err, min=0.0, step=0.5,
                                                  visible=errors)
            self.object_list = gui.add_dropdown("object", ("-",))
            self.object_info = gui.add_markdown("")
            if self.view.kind != "track":
                self.rank_control = gui.add_dropdown("candidates by", ("rotation", "translation"))
                self.rank_control.on_update(lambda _: self._on_rank(str(self.rank_control.value)))
            self.candidate_info = gui.add_markdown("")
            self.mode_image = gui.add_image(np.full((8, 8, 3), 255, np.uint8), format="png", visible=False)
        for control in (self.list_mode, self.rot_threshold, self.trans_threshold):
            control.on_update(lambda _: self._on_filter())
        self.object_list.on_update(lambda _: self._on_pick(str(self.object_list.value)))

    def _build_track_controls(self) -> None:
        gui, track = self.server.gui, self.view.track
        with gui.add_folder("Tracking"):
            self.frame_slider = gui.add_slider("frame", 0, len(self.view.frames) - 1, 1, 0)
            self.play_button = gui.add_button("play")
            self.fps = gui.add_number("frames per second", 5.0, min=0.5, max=30.0, step=0.5)
            self.running_text = gui.add_markdown("")
            frames = np.arange(len(self.view.frames), dtype=np.float64)
            self.running_plot = gui.add_uplot(
                (frames, 100 * np.nan_to_num(track.running[:, 1])),
                ({"label": "frame"}, {"label": "running 5°5cm (%)", "stroke": rgb_hex(TRUTH_COLOR), "width": 2}),
                title="running 5°5cm (%)", scales={"x": {"time": False}, "y": {"range": [0, 100]}}, aspect=2.6)
            self.failure_list = gui.add_dropdown("jump to failure", ("-",))
        self.frame_slider.on_update(lambda _: self._on_frame(int(self.frame_slider.value)))
        self.play_button.on_click(lambda _: self._toggle_play())
        self.failure_list.on_update(lambda _: self._on_failure(str(self.failure_list.value)))
        self._refresh_failures()

    def _refresh_failures(self) -> None:
        """The run's failures (worst first) in the tracking panel's list."""
        lines = self.view.track.failures(self.max_rot_err, self.max_trans_err)[:MAX_LISTED]
        self.failure_options = {
            f"frame {r['frame']} · {r['instance']}  {r['rot_err']:.1f}° {r['trans_err']:.1f} cm": r for r in lines}
        with self._muted():
            self.failure_list.options = [f"{len(lines)} failures shown (worst first)", *self.failure_options]

    def _on_failure(self, label: str) -> None:
        with self.lock:
            line = self.failure_options.get(label)
            if self.muted or line is None:
                return
            self._load_track_frame(int(line["frame"]))
            objects = self.view.frames[int(line["frame"])].objects
            self.selected = next((o for o in objects if o.name == line["instance"]), None)
            self._show(int(line["frame"]), move_camera=False)

    # -- state ----------------------------------------------------------------------------------
    def _listed(self) -> list[ObjectView]:
        if self.view.kind == "track":
            objects = self.view.frames[self.frame_index].objects
        else:
            objects = self.view.objects()
        return ordered_objects(objects, str(self.list_mode.value), self.max_rot_err, self.max_trans_err)

    def _refresh_list(self) -> None:
        """Rebuild the object list's options (keeping the selection when it is still listed)."""
        listed = self._listed()
        if self.selected is None:  # the first listed object of the frame shown
            shown = self.view.frames[self.frame_index].objects
            self.selected = next((o for o in listed if any(o is s for s in shown)), None)
        self.options = {}
        for obj in listed:
            frame = f" · {self.view.frames[self._frame_of(obj)].frame_id}" if self.view.kind == "eval" else ""
            mark = " ✗" if obj.failed(self.max_rot_err, self.max_trans_err) else ""
            self.options[f"{object_label(obj)}{frame}{mark}"] = obj
        labels = list(self.options) or ["(no failures)"]
        current = next((k for k, o in self.options.items() if o is self.selected), labels[0])
        with self._muted():
            self.object_list.options = labels
            self.object_list.value = current

    @contextlib.contextmanager
    def _muted(self) -> Iterator[None]:
        """Set controls without running their callbacks (see :attr:`muted`)."""
        self.muted = True
        try:
            yield
        finally:
            self.muted = False

    def _frame_of(self, obj: ObjectView) -> int:
        return next(i for i, f in enumerate(self.view.frames) if any(o is obj for o in f.objects))

    def _start(self, frame: int | None, object_index: int | None) -> None:
        with self.lock:
            if self.view.kind == "track":
                self._load_track_frame(frame or 0)
            objects = self.view.objects()
            chosen = next((o for o in objects if o.index == object_index), None) if object_index is not None else None
            if chosen is None and frame is None and self.view.kind != "track":
                listed = self._listed()
                chosen = listed[0] if listed else (objects[0] if objects else None)
            self.selected = chosen
            if chosen is not None and self.view.kind != "track":
                frame = self._frame_of(chosen)
            self._show(frame or 0, move_camera=True)

    def _load_track_frame(self, index: int) -> None:
        from rfmpose.viewer.tracks import frame_objects

        frame_objects(self.view, index)

    def _show(self, index: int, move_camera: bool | None = None) -> None:
        """Draw frame ``index`` with the selection (the caller holds the lock); the camera moves to
        it when ``move_camera`` (default: for another scene, i.e. not in a track, whose frames
        share one scene: the user's view stays while it plays)."""
        self.frame_index = index
        if self.view.kind == "track":
            self._load_track_frame(index)
            self.drawer.tracks(self.view.track, index)
            self._update_running()
        frame = self.view.frames[index]
        if self.selected is not None and all(o is not self.selected for o in frame.objects):
            # A track's instance is a new object in every frame: keep following it by name.
            self.selected = next((o for o in frame.objects if o.name == self.selected.name), None)
        self.drawer.frame(self.view.frame_cloud(index))
        self.drawer.objects(frame.objects, self.max_rot_err, self.max_trans_err)
        if hasattr(self, "frame_slider") and int(self.frame_slider.value) != index:
            with self._muted():
                self.frame_slider.value = index
        self._refresh_list()
        self._show_selection()
        if move_camera if move_camera is not None else self.view.kind != "track":
            self._move_cameras()

    def _move_cameras(self) -> None:
        """Point the initial camera (of pages opened later) and every open page's camera at the view."""
        position, look_at = self.camera_pose()
        self._set_camera(self.server.initial_camera, position, look_at)
        for client in self.server.get_clients().values():
            self._set_camera(client.camera, position, look_at)

    def _show_selection(self) -> None:
        obj = self.selected
        if obj is None or obj.candidates is None:
            self.drawer.clear("candidates")
            self.mode_image.visible = False
        else:
            from rfmpose.viewer.modemap import mode_map

            self.drawer.candidates(obj, self.rank_by)
            modes = candidate_modes(obj.candidates.R, obj.symmetric)
            self.mode_image.image = mode_map(obj.candidates, obj.estimate.R, obj.symmetric, modes, self.rank_by)
            self.mode_image.visible = True
        self.object_info.content = object_text(obj, self.max_rot_err, self.max_trans_err) if obj else ""
        self.candidate_info.content = candidates_text(obj, self.view, self.rank_by) if obj else ""

    def _update_running(self) -> None:
        n, acc, rot, trans = self.view.track.running[self.frame_index]
        total = len(self.view.frames)
        if n > 0:
            text = (f"frame **{self.frame_index + 1} / {total}** ({self.view.frames[self.frame_index].frame_id})  \n"
                    f"running 5°5cm **{100 * acc:.1f} %** of {int(n)} scored instance-frames, "
                    f"mean {rot:.1f}° / {trans:.2f} cm")
        else:
            text = f"frame **{self.frame_index + 1} / {total}**: nothing scored yet"
        self.running_text.content = text
        upto = self.frame_index + 1
        frames = np.arange(upto, dtype=np.float64)
        self.running_plot.data = (frames, 100 * np.nan_to_num(self.view.track.running[:upto, 1]))

    # -- camera ---------------------------------------------------------------------------------
    def camera_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """``(position, look_at)``: above and behind the camera's view of the frame's objects, far
        enough to take them all in, or close to the selected object (``look="object"``)."""
        frame = self.view.frames[self.frame_index]
        chosen = [self.selected] if self.look == "object" and self.selected is not None else frame.objects
        low, high = _extent(chosen)
        centre = (low + high) / 2.0
        scale, margin = (1.5, 0.12) if self.look == "object" else (1.1, 0.15)
        reach = scale * float(np.max(high - low)) + margin
        back = -centre / max(np.linalg.norm(centre), 1e-6)  # towards the real camera
        up = np.asarray(UP)
        direction = back * np.cos(np.radians(35)) + up * np.sin(np.radians(35))
        # Looking a little right of the objects puts them in the middle of the part of the page
        # that the panel (on the right) leaves free.
        look_at = centre + np.array([0.22 * reach, 0.0, 0.0])
        return look_at + reach * direction / np.linalg.norm(direction), look_at

    @staticmethod
    def _set_camera(camera: Any, position: np.ndarray, look_at: np.ndarray) -> None:
        """Point a client's camera (or the server's initial camera) with the scene's up (−y)."""
        camera.position = position
        camera.look_at = look_at
        if hasattr(camera, "up_direction"):  # a client's camera; the initial camera calls it `up`
            camera.up_direction = UP
        else:
            camera.up = UP

    # -- callbacks ------------------------------------------------------------------------------
    def _on_frame(self, index: int) -> None:
        with self.lock:
            if not self.muted and index != self.frame_index:
                self._show(index)

    def _on_pick(self, label: str) -> None:
        with self.lock:
            obj = self.options.get(label)
            if self.muted or obj is None or obj is self.selected:
                return
            self.selected = obj
            index = self._frame_of(obj)
            if index != self.frame_index:
                self._show(index)
            else:
                self._show_selection()

    def _on_filter(self) -> None:
        with self.lock:
            if self.muted:
                return
            self.max_rot_err = float(self.rot_threshold.value)
            self.max_trans_err = float(self.trans_threshold.value)
            self.drawer.objects(self.view.frames[self.frame_index].objects, self.max_rot_err, self.max_trans_err)
            self._refresh_list()
            self._show_selection()
            if self.view.kind == "track":
                self._refresh_failures()

    def _on_rank(self, rank_by: str) -> None:
        with self.lock:
            self.rank_by = rank_by
            self._show_selection()

    def _on_look(self, event: Any) -> None:
        with self.lock:
            self.look = "object" if event.target.value == "selected object" else "frame"
            position, look_at = self.camera_pose()
            if event.client is not None:
                self._set_camera(event.client.camera, position, look_at)

    def _toggle_play(self) -> None:
        """Start playing, or stop and wait for the player to finish its frame."""
        with self.lock:
            self.playing = not self.playing
            self.play_button.label = "pause" if self.playing else "play"
            player = self.player
            if self.playing:
                self.player = threading.Thread(target=self._play, daemon=True)
                self.player.start()
        if not self.playing and player is not None:
            player.join(timeout=10)

    def _play(self) -> None:
        """Step through the frames (from the first again after the last) while playing."""
        while True:
            start = time.perf_counter()
            with self.lock:
                if not self.playing:
                    return
                self._show((self.frame_index + 1) % len(self.view.frames))
            pause = 1.0 / max(float(self.fps.value), 0.1) - (time.perf_counter() - start)
            time.sleep(max(pause, 0.0))

    def expected_nodes(self) -> list[str]:
        """Scene names of what is drawn now (a page showing all of them shows the whole view)."""
        return self.drawer.names()

    def expected_glyphs(self) -> int:
        """Characters of the labels drawn now (a page drawing as many glyphs shows them all)."""
        return self.drawer.glyphs()
