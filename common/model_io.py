"""The calibrated model as data: a DH table with units and standard deviations, and iKin's text block."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from common import dh, robots

Array = NDArray[np.float64]


def dh_table(model: robots.Chain, x: Array, cov: Array | None) -> dict[str, Any]:
    """The calibrated model as plain data: per link a, d (mm), alpha, offset (deg), with 1-sigma."""
    table = robots.state_to_table(x, model.kinds)
    std = np.full(x.size, np.nan) if cov is None else np.sqrt(np.maximum(np.diag(cov), 0.0))
    std_t = robots.state_to_table(std, model.kinds)
    links = []
    for i, name in enumerate(model.joint_names):
        row: dict[str, Any] = {"joint": name}
        for j, p in enumerate(dh.PARAM_NAMES):
            p = "beta" if p == "d" and model.kinds[i] == dh.HAYATI else p  # deg, the link's rotation about y
            row[p] = float(table[i, j])
            row[f"{p}_std"] = float(std_t[i, j])
        row["min_deg"] = float(np.degrees(model.lower[i]))
        row["max_deg"] = float(np.degrees(model.upper[i]))
        links.append(row)
    out: dict[str, Any] = {
        "model": model.name,
        "convention": "standard DH, T = Rz(q + offset) Tz(d) Tx(a) Rx(alpha); a link with beta is Hayati's, "
        "T = Rz(q + offset) Tx(a) Rx(alpha) Ry(beta)",
        "units": {"a": "mm", "d": "mm", "alpha": "deg", "offset": "deg", "beta": "deg", "limits": "deg"},
        "base": model.base.tolist(),
        "links": links,
    }
    camera = dh.split_state(x, model.n_joints)[1]
    if camera is not None:
        # The fixed camera's error as the robot estimated it (common.dh: E, what it sees of its root frame).
        cam_std = dh.split_state(std, model.n_joints)[1]
        assert cam_std is not None
        values, sigmas = robots.camera_to_mm_deg(camera), robots.camera_to_mm_deg(cam_std)
        out["camera_error"] = {
            "convention": "E = [exp(r) | t] of the root frame: the root as the camera shows it (t in mm, r in deg)",
            **{name: float(v) for name, v in zip(dh.CAMERA_NAMES, values, strict=True)},
            **{f"{name}_std": float(v) for name, v in zip(dh.CAMERA_NAMES, sigmas, strict=True)},
        }
    return out


def ikin_block(model: robots.RobotModel, x: Array, tool_on_tip: Array | None = None) -> str:
    """iKin's configuration-file block: H0, then per link A, D (m), alpha, offset, min, max (deg), HN;
    ``tool_on_tip``: a description's tool (the observed frame on its tip link), taken off HN so that the
    chain ends at the tip link, the frame the robot's own software names."""
    lines = [f"numLinks {model.n_joints}", "H0 (" + " ".join(f"{v:.9g}" for v in model.base.ravel()) + ")"]
    table = dh.split_state(x, model.n_joints)[0].reshape(-1, dh.PARAMS_PER_LINK)
    for i in range(model.n_joints):
        a, d, alpha, off = table[i]
        lines.append(
            f"link_{i} (A {a:.9g}) (D {d:.9g}) (alpha {np.degrees(alpha):.9g}) (offset {np.degrees(off):.9g})"
            f" (min {np.degrees(model.lower[i]):.6g}) (max {np.degrees(model.upper[i]):.6g})"
        )
    hn = model.tool if tool_on_tip is None else model.tool @ np.linalg.inv(tool_on_tip)
    lines.append("HN (" + " ".join(f"{v:.9g}" for v in hn.ravel()) + ")")
    return "\n".join(lines) + "\n"
