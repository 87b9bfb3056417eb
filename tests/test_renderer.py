"""The renderers: the one-pass lit shader (the default) and SAPIEN's deferred pipeline find the same markers."""

from __future__ import annotations

import numpy as np
import pytest

from common import robots
from common.markers import PALM_ID
from common.noise import MarkerNoise, view_geometry
from common.rotations import rotation_angle
from tests.graphical import require_sapien


def test_a_renderer_is_named_or_a_shader_directory(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from bodyschema.calibration import RunConfig
    from components.simulator.graphical import GraphicalConfig
    from components.simulator.scene import LIT_SHADER, shader_dir

    assert shader_dir("sapien") == "default"  # SAPIEN's own name for its pipeline
    with pytest.raises(ValueError, match="renderer must be one of lit, sapien"):
        shader_dir("default")  # the name before the lit default: SAPIEN's own is "sapien" now
    assert shader_dir("lit") == str(LIT_SHADER) and (LIT_SHADER / "gbuffer.frag").is_file()
    assert shader_dir(str(tmp_path)) == str(tmp_path)
    with pytest.raises(ValueError, match="renderer must be one of"):
        GraphicalConfig(shader="raytraced")
    with pytest.raises(ValueError, match="renderer must be"):
        RunConfig(setting="graphical", robot="urdf", renderer="fast")
    with pytest.raises(ValueError, match="needs the graphical setting"):
        RunConfig(setting="geometric", renderer="sapien")


def test_the_lit_renderer_draws_markers_the_vision_recovers_where_sapiens_does() -> None:
    require_sapien()
    from components.simulator.graphical import GraphicalConfig, GraphicalSimulator
    from components.vision.core import MarkerDetector, estimate_hand

    truth = robots.get_model("urdf")
    sims = {name: GraphicalSimulator(GraphicalConfig(shader=name)) for name in ("sapien", "lit")}
    detector = MarkerDetector(sims["lit"].layout.length)
    rng = np.random.default_rng(3)
    checked = 0
    for _ in range(60):
        q = truth.random_joints(rng)
        frames = {n: s.capture(q, truth.fk(q[None], truth.x)[0, :3, 3]) for n, s in sims.items()}
        lit = frames["lit"]
        assert np.abs(lit.t_root_hand_true - frames["sapien"].t_root_hand_true).max() < 1e-9  # the same scene
        # Each scene keeps its own shader (SAPIEN's shader directory is global): lit's background is black.
        assert np.median(lit.pixels) < np.median(frames["sapien"].pixels)
        phi = view_geometry(lit.t_root_cam, lit.t_root_hand_true @ sims["lit"].layout.markers[PALM_ID])[1]
        if not (20.0 < phi < 60.0 and lit.gaze.on_target):
            continue
        for name, frame in frames.items():
            est = estimate_hand(
                detector.detect(frame.pixels, frame.intrinsics), frame.t_root_cam, sims[name].layout, MarkerNoise()
            )
            assert not isinstance(est, str), (name, est)
            assert np.linalg.norm(est.t_root_hand[:3, 3] - frame.t_root_hand_true[:3, 3]) < 0.01
            assert np.degrees(rotation_angle(est.t_root_hand[:3, :3], frame.t_root_hand_true[:3, :3])) < 5.0
        # The markers' segmentation (the miss causes' truth) comes from the lit shader too.
        shown, full = lit.views[0].marker_pixels[PALM_ID]
        assert full > 0 and shown > 0.5 * full
        checked += 1
        if checked == 3:
            break
    assert checked == 3, "no well-placed palm among 60 random configurations"


def test_the_miss_causes_segmentation_is_read_when_asked_and_never_from_a_later_frame() -> None:
    require_sapien()
    from bodyschema.calibration import _graphical_simulator

    sim = _graphical_simulator(None)
    truth = robots.get_model("urdf")
    rng = np.random.default_rng(11)
    qs = [truth.random_joints(rng) for _ in range(2)]
    first = sim.capture(qs[0], truth.fk(qs[0][None], truth.x)[0, :3, 3])
    eager = sim.scene.marker_pixels(first.t_root_cam, first.intrinsics, "right")
    assert dict(first.marker_pixels) == eager  # asked before the eye renders again: this frame's
    second = sim.capture(qs[1], truth.fk(qs[1][None], truth.x)[0, :3, 3])
    assert dict(first.marker_pixels) == eager  # read once, kept
    later = sim.capture(qs[0], truth.fk(qs[0][None], truth.x)[0, :3, 3])
    with pytest.raises(RuntimeError, match="segmentation is gone"):
        second.marker_pixels.get(0)
    assert dict(later.marker_pixels) == eager  # the same pose again gives the same segmentation


def test_the_lit_shader_holds_the_scenes_lights() -> None:
    """The lit shader's constant lights are the scene's (it does not read SAPIEN's scene buffer)."""
    import re

    from components.simulator.scene import AMBIENT_LIGHT, DIRECTIONAL_LIGHTS, LIT_SHADER

    text = (LIT_SHADER / "gbuffer.frag").read_text()
    body = text[text.index("void main()") :]
    assert "sceneBuffer" not in body

    def vectors(name: str) -> list[tuple[float, ...]]:
        decl = re.search(rf"const vec3 {name}(\[\d+\])? = (.*);", text)
        assert decl is not None, name
        out = []
        for args in re.findall(r"vec3\(([^()]*)\)", decl.group(2)):
            v = tuple(float(a) for a in args.split(","))
            out.append(v * 3 if len(v) == 1 else v)
        return out

    assert vectors("AMBIENT") == [AMBIENT_LIGHT]
    assert vectors("LIGHT_DIRECTIONS") == [d for d, _ in DIRECTIONAL_LIGHTS]
    assert vectors("LIGHT_COLOURS") == [c for _, c in DIRECTIONAL_LIGHTS]


def test_the_lit_renderer_draws_every_scene_of_a_process() -> None:
    """Scenes made one after another, each freed before the next (a process's repetitions): no eye's colour
    picture is black while its segmentation shows the arm (the shader that read SAPIEN's scene buffer drew
    one camera in three black from the fifth scene on, at scenes 4, 5, 7, 8, 10, 11; the cause not known)."""
    require_sapien()
    import gc

    from common.truth import Wear
    from components.simulator.graphical import GraphicalConfig, GraphicalSimulator

    truth = robots.get_model("urdf")
    q = truth.random_joints(np.random.default_rng(5))
    for k in range(12):
        sim = GraphicalSimulator(GraphicalConfig(eye="both", wear=Wear(7710 + k), shader="lit"))
        frame = sim.capture(q, truth.fk(q[None], truth.x)[0, :3, 3])
        for view in frame.views:
            seg = sim.scene.cameras[view.eye].get_picture("Segmentation")[..., 1]
            assert (seg > 0).sum() > 1000 and view.pixels.mean() > 5.0, (k, view.eye, view.pixels.mean())
        del sim, frame
        gc.collect()


def test_the_renderer_setting_names_the_renderers_and_old_recordings_replay_with_sapiens() -> None:
    """The simulator's setting takes exactly the renderers' names, the default's by default; a graphical
    recording of ``up`` without a renderer (made before the lit default, which recorded only a renderer
    other than the default: SAPIEN's) replays with SAPIEN's pipeline, a recorded one or ``--set`` wins."""
    import typing

    from bodyschema.recording import Recording, replay_settings
    from common.camera import DEFAULT_RENDERER, RENDERERS
    from common.settings import SimulatorSettings

    hints = typing.get_type_hints(SimulatorSettings)
    assert set(typing.get_args(hints["renderer"])) == set(RENDERERS)
    assert SimulatorSettings().renderer == DEFAULT_RENDERER
    old = Recording([], {"setting": "graphical", "seed": 3})
    assert replay_settings(old, {})["renderer"] == "sapien"
    assert replay_settings(old, {"renderer": "lit"})["renderer"] == "lit"
    new = Recording([], {"setting": "graphical", "renderer": "lit"})
    assert replay_settings(new, {})["renderer"] == "lit"
    assert "renderer" not in replay_settings(Recording([], {"setting": "geometric"}), {})
    assert "renderer" not in replay_settings(Recording([], {}), {})  # `record`'s: no settings, nothing guessed
