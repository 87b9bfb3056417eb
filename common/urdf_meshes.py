"""Where a URDF's meshes are, and how they are oriented: shared by the renderer (components.simulator) and
the robot's model of its own body (common.body_occlusion), so that both pose the same triangles."""

from __future__ import annotations

from pathlib import Path

ERD_PACKAGE = "package://example-robot-data/robots/"


def mesh_file(filename: str, urdf: Path) -> Path:
    """A URDF mesh reference as a file: ``package://example-robot-data/robots/...`` in the installed
    example-robot-data, another ``package://PKG/...`` in the nearest folder above the URDF named PKG, else a
    path relative to the URDF."""
    if filename.startswith(ERD_PACKAGE):
        from common.urdf_dh import example_robot_data_file

        try:
            return example_robot_data_file(
                "cmeel.prefix/share/example-robot-data/robots/" + filename[len(ERD_PACKAGE) :]
            )
        except FileNotFoundError as exc:
            raise ValueError(f"mesh {filename!r}: {exc}") from None
    if filename.startswith("package://"):
        package, _, rest = filename[len("package://") :].partition("/")
        for folder in urdf.resolve().parents:
            if folder.name == package:
                return folder / rest
        raise ValueError(f"mesh {filename!r}: no folder named {package!r} above {urdf}")
    return Path(filename) if Path(filename).is_absolute() else urdf.parent / filename


def y_up_collada(mesh: Path) -> bool:
    """Whether a COLLADA file declares Y up (SAPIEN's importer ignores the declaration)."""
    if mesh.suffix.lower() != ".dae":
        return False
    head = mesh.read_text(errors="ignore")[:4000]
    return "<up_axis>Y_UP</up_axis>" in head
