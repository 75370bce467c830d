"""The panel's draw code against a recording stand-in for UILayout (headless Blender cannot draw):
every field it shows exists in the scene settings, every button's operator exists and gets only
properties it has, and the job box shows progress and a cancel button while a job runs."""

from __future__ import annotations

import importlib
from types import SimpleNamespace

import bpy


class Layout:
    """Records prop/operator calls; operator() returns a namespace that checks property names."""

    def __init__(self, log: list) -> None:
        self.log = log
        self.use_property_split = False
        self.enabled = True

    def _child(self, *a, **k) -> Layout:
        return Layout(self.log)

    column = row = box = grid_flow = _child

    def prop(self, data, name, **kw) -> None:
        assert hasattr(data, name), name
        self.log.append(("prop", name))

    def operator(self, idname, **kw):
        mod, name = idname.split(".")
        rna = getattr(getattr(bpy.ops, mod), name).get_rna_type()  # KeyError if not registered
        names = {p.identifier for p in rna.properties}
        self.log.append(("operator", idname))

        class Props(SimpleNamespace):
            def __setattr__(self, key, value):
                assert key in names, f"{idname} has no property {key!r}"
                super().__setattr__(key, value)

        return Props()

    def label(self, **kw) -> None:
        self.log.append(("label", kw.get("text")))

    def progress(self, **kw) -> None:
        self.log.append(("progress", kw.get("factor")))

    def separator(self, **kw) -> None:
        pass


def _draw(panel_cls) -> list:
    log: list = []
    panel_cls.draw(SimpleNamespace(layout=Layout(log)), bpy.context)
    return log


def test_panels_draw(addon) -> None:
    for name in ("NS_PT_main", "NS_PT_import", "NS_PT_dataset", "NS_PT_reconstruct"):
        assert _draw(getattr(bpy.types, name))
    ops = [x[1] for x in _draw(bpy.types.NS_PT_import) if x[0] == "operator"]
    assert ops == [
        "ns.import_bundle",
        "ns.import_dataset_instance",
        "ns.import_nerf",
        "ns.import_srn",
    ]
    bpy.context.scene.neural_scenes.rc_source = "SELECTION"
    props = [x[1] for x in _draw(bpy.types.NS_PT_reconstruct) if x[0] == "prop"]
    assert "rc_selection_views" in props and "rc_instance" not in props


def test_job_box_shows_progress_and_cancel(addon, tmp_path) -> None:
    jobs = importlib.import_module(f"{addon.__name__}.jobs")
    runner = importlib.import_module(f"{addon.__name__}.runner")

    def steps():
        yield jobs.Progress(1, 4, "halfway there")
        yield jobs.Progress(2, 4, "halfway there")

    runner.start("dataset", jobs.StepJob(steps(), "test job"))
    runner.poll("dataset")
    log = _draw(bpy.types.NS_PT_dataset)
    assert ("progress", 0.25) in log or any(x == ("prop", "progress") for x in log)
    assert ("operator", "ns.cancel_job") in log
    runner.cancel("dataset")
    log = _draw(bpy.types.NS_PT_dataset)
    assert ("operator", "ns.cancel_job") not in log
    assert any(x[0] == "label" and x[1] and x[1].startswith("cancelled") for x in log)


def test_preferences_draw(addon) -> None:
    prefs = bpy.context.preferences.addons["bl_ext.user_default.neural_scenes"].preferences
    log: list = []
    keys = ("python_path", "core_python_path", "project_root", "log_dir", "setup_python",
            "setup_wheels", "setup_index_url", "setup_dir")  # fmt: skip
    type(prefs).draw(
        SimpleNamespace(layout=Layout(log), **{k: getattr(prefs, k) for k in keys}), bpy.context
    )
    assert [x[1] for x in log if x[0] == "prop"] == list(keys)
    assert ("operator", "ns.setup_reconstruction") in log


def test_interpreter_resolution(addon) -> None:
    import sys

    prefs = importlib.import_module(f"{addon.__name__}.preferences")
    P = prefs.PrefValues
    # the bpy module: this Python runs datagen and (without a setting) core
    assert prefs.running_as_bpy_module()
    assert prefs.datagen_launcher(P()) == [sys.executable, "-m", "datagen"]
    assert prefs.core_python(P()) == sys.executable
    assert prefs.datagen_launcher(P(python_path="/envs/bpy/bin/python")) == [
        "/envs/bpy/bin/python",
        "-m",
        "datagen",
    ]
    assert prefs.core_python(P(python_path="/envs/bpy/bin/python")) == "/envs/bpy/bin/python"
    assert (
        prefs.core_python(P(python_path="/a/python", core_python_path="/b/python")) == "/b/python"
    )
    # a Blender binary as the datagen 'Python': datagen's entry script inside it; core needs its own
    launcher = prefs.datagen_launcher(P(python_path="/opt/blender-4.5/blender"))
    assert launcher[0] == "/opt/blender-4.5/blender" and launcher[-1] == "--"
    assert launcher[launcher.index("--python") + 1].endswith("datagen/blender/entry.py")
    assert prefs.core_python(P(python_path="/opt/blender-4.5/blender")) == sys.executable
    # children find the extension's datagen first; core jobs the checkout first
    # (and the extension's wheels, which Blender installed; core jobs not: core's environment
    # has its own versions)
    ext = str(prefs.EXTENSION_DIR)
    site = prefs.extension_site_packages()
    assert site is not None and (site / "trimesh").is_dir() and (site / "scipy").is_dir()
    assert str(site) in sys.path  # Blender put it there when it installed the wheels
    assert prefs.child_pythonpath(P(project_root="/repo")) == [ext, str(site), "/repo"]
    assert prefs.child_pythonpath(P(project_root="/repo"), for_core=True) == ["/repo", ext]
    assert prefs.child_pythonpath(P(), for_core=True) == [ext]  # the zip carries core
    # the real preferences are found under the extension's package name
    assert isinstance(prefs.get_prefs(), prefs.NS_AddonPreferences)
    assert prefs.ADDON_ID == "bl_ext.user_default.neural_scenes"
