"""The pybullet scene of a sewing cell: arm with sewing head, positioner with template, floor.

:class:`Scene` is the one place that connects to pybullet. It loads

- the arm URDF named in the cell at ``T_world_base``; when that URDF has no sewing head (no
  ``needle`` link) the head is merged onto ``flange_link`` at the cell's ``T_flange_needle``;
  when it has one, its flange-to-needle transform must equal the cell's;
- the positioner, generated from the cell's DH table with its links drawn, the template on
  ``pbase`` (the hat's meshes or the cell's mesh file) and a mount post from the last link
  to the template, at ``T_world_temp``;
- a floor slab at world z = 0.

Public attributes (stable API, used by the calibration tools too): ``client``, ``arm_id``,
``positioner_id``, ``floor_id``, ``pbase_link_index``, ``flange_link_index``,
``needle_link_index``, ``arm_joint_indices``, ``positioner_joint_indices``, ``chain``
(double-precision kinematics of the arm, :class:`sewtwin.sim.chain.Chain`), ``cell``, ``gui``
(True when the GUI really opened).
Methods: :meth:`set_arm`, :meth:`set_positioner`, :meth:`close` (also a context manager).
"""

from __future__ import annotations

import importlib.resources
import os
import re
import tempfile
from pathlib import Path

import numpy as np

from sewtwin.errors import ConfigError
from sewtwin.sim import urdfgen
from sewtwin.sim.chain import Chain, read_chain
from sewtwin.transforms import invert_transform, pose_from_transform

__all__ = ["Scene", "resolve_urdf", "template_geometry", "FLOOR_HALF_EXTENT"]

FLOOR_HALF_EXTENT = 2.0  # m


def resolve_urdf(spec: str, cell_file=None) -> Path:
    """File of an arm URDF named in a cell file.

    Parameters
    ----------
    spec : str
        ``builtin:NAME`` (a file of the shipped ``urdf`` package), ``pybullet_data:NAME``
        (pybullet's data folder) or a path (relative paths are taken relative to the cell
        file). ``NAME`` must stay inside its folder (``builtin:/etc/passwd`` and
        ``builtin:../x`` are refused).
    cell_file : path-like, optional
        The cell file, for error messages and relative paths.

    Returns
    -------
    Path

    Raises
    ------
    ConfigError
        The name leaves its folder, or the file does not exist, is a folder or is not a
        regular file.
    """
    def refuse(msg: str) -> ConfigError:
        return ConfigError(msg, file=cell_file, field="arm.urdf")

    for prefix in ("builtin:", "pybullet_data:"):
        if not spec.startswith(prefix):
            continue
        name = spec[len(prefix):]
        if prefix == "builtin:":
            folder = Path(str(importlib.resources.files("sewtwin.urdf")))
        else:
            import pybullet_data

            folder = Path(pybullet_data.getDataPath())
        path = folder / name
        inside = not Path(name).is_absolute() and ".." not in Path(name).parts and \
            folder.resolve() in path.resolve().parents
        if not inside:
            shipped = ", ".join(sorted(p.name for p in folder.glob("*.urdf")))[:200]
            raise refuse(f"{spec[:80]!r} leaves the {prefix[:-1]} folder; expected "
                         f"{prefix}NAME with NAME a file in it"
                         + (f" ({shipped})" if prefix == "builtin:" else ""))
        break
    else:
        path = Path(spec)
        if not path.is_absolute() and cell_file is not None:
            path = Path(cell_file).parent / path
    if path.is_dir():
        raise refuse(f"URDF {str(path)!r} is a folder; expected a URDF file")
    if not path.exists():
        raise refuse(f"URDF file {str(path)!r} not found (from {spec!r})")
    if not path.is_file():
        raise refuse(f"URDF {str(path)!r} is not a regular file (a device or a pipe)")
    return path


def template_geometry(cell, tmp: Path, cell_file=None):
    """Mesh files of the cell's template on the pbase link, and its mount post.

    The hat template is written by :func:`sewtwin.sim.urdfgen.template_meshes` (two convex
    solids). A mesh template is written in metres as OBJ for drawing; for collisions a
    convex mesh is used as it is (pybullet takes the convex hull of a mesh) and any other is
    split into convex parts by pybullet's V-HACD first, so the clearance check does not see
    its hollows as solid.

    Parameters
    ----------
    cell : sewtwin.cell.Cell
    tmp : Path
        Directory for the generated files.
    cell_file : path-like, optional

    Returns
    -------
    parts : list of (visual_file, collision_file, material)
    mount : ((3,), (3,)) ndarray
        Mount post end points in pbase (m): the last DH frame's origin and the closest
        template point to it.
    """
    from sewtwin.surface import template_surface

    tpl = cell.template
    if tpl.kind == "ellipsoid_crown":
        files = urdfgen.template_meshes(tpl.semi_axes, tpl.height, tpl.brim_z, tpl.band_height)
        for name, text in files.items():
            (tmp / name).write_text(text)
        parts = [(str(tmp / "template_shell.obj"), str(tmp / "template_shell.obj"), "fabric"),
                 (str(tmp / "template_plate.obj"), str(tmp / "template_plate.obj"), "wood")]
        # the plate is the template's foot: the mount holds its underside
        a, b = tpl.semi_axes
        foot = np.array([0.0, 0.0, 0.0])
        p_last = invert_transform(cell.positioner.T_last_pbase)[:3, 3]
        inside = (p_last[0] / a) ** 2 + (p_last[1] / b) ** 2 <= 1 and \
            0 <= p_last[2] <= tpl.brim_z + tpl.height
        return parts, (p_last, p_last if inside else foot)
    if tpl.kind != "mesh":
        raise _cell_error(cell, "template.kind",
                          f"template kind {tpl.kind!r} is not supported by the twin")
    surf = template_surface(tpl, cell_file)
    visual = tmp / "template_mesh.obj"
    surf.mesh.export(str(visual))
    collision = visual
    if not surf.mesh.is_convex:
        collision = _convex_parts(surf.mesh, visual, tmp)
    p_last = invert_transform(cell.positioner.T_last_pbase)[:3, 3]
    hit = surf.closest(p_last[None])
    inside = bool(surf.mesh.contains(p_last[None])[0])
    return [(str(visual), str(collision), "fabric")], \
        (p_last, p_last if inside else hit.point[0])


def _convex_parts(mesh, visual: Path, tmp: Path) -> Path:
    """Convex decomposition (pybullet V-HACD) of a concave template mesh, as one OBJ."""
    import pybullet as p

    out = tmp / "template_collision.obj"
    log = tmp / "vhacd.log"
    p.vhacd(str(visual), str(out), str(log), resolution=200000, concavity=0.0005)
    if not out.is_file() or out.stat().st_size == 0:
        raise ConfigError("pybullet V-HACD could not split the template mesh into convex "
                          "parts for the collision checks", field="template.mesh")
    return out


class _PybulletLoadError(ConfigError):
    """pybullet refused a URDF that passed our checks (its reasons are in its output)."""


def _cell_error(cell, field: str, message: str) -> ConfigError:
    """A ConfigError about a field of the cell file, with its line where known."""
    from sewtwin.yamlio import field_line

    lines = getattr(cell, "lines", None) or {}
    return ConfigError(message, file=getattr(cell, "path", None), field=field,
                       line=field_line(lines, field) if lines else None)


class Scene:
    """A pybullet world holding one sewing cell.

    Parameters
    ----------
    cell : sewtwin.cell.Cell
    gui : bool
        Open the pybullet GUI (falls back to DIRECT with a warning when no display exists).
    time_step : float, s
        Physics step (1 kHz by default).

    Raises
    ------
    ConfigError
        Missing or invalid arm URDF, flange link not found, fewer than 6 revolute joints on
        the way to the flange, or a built-in head that disagrees with the cell's tool.
    """

    def __init__(self, cell, gui: bool = False, *, time_step: float = 1e-3) -> None:
        from sewtwin.sim.quiet import captured_output, import_pybullet

        p = import_pybullet()  # without its "pybullet build time" line
        self._p = p
        self.cell = cell
        self.time_step = float(time_step)
        self._tmp = tempfile.TemporaryDirectory(prefix="sewtwin-scene-")
        tmp = Path(self._tmp.name)
        cell_file = getattr(cell, "path", None)
        arm = cell.arm
        self.T_world_base = np.asarray(arm.T_world_base, dtype=float)
        self.T_flange_needle = np.asarray(arm.T_flange_needle, dtype=float)
        self.T_world_temp = np.asarray(cell.T_world_temp, dtype=float)

        # ---- arm: kinematics first (clear errors before pybullet sees the file)
        try:
            src = resolve_urdf(arm.urdf, cell_file)
        except ConfigError as e:
            raise _cell_error(cell, "arm.urdf", e.message) from None
        self.arm_urdf_source = src
        try:
            chain = read_chain(src, arm.flange_link)
        except ConfigError as e:
            if e.field != "arm.flange_link" and e.line is not None:
                # a malformed URDF: its own file and line say where; and which cell uses it
                ref = _cell_error(cell, "arm.urdf", "")
                ref = ref.file + (f":{ref.line}" if ref.line else "") if ref.file else "the cell"
                raise ConfigError(f"{e.message} (the arm.urdf of {ref})", file=e.file,
                                  line=e.line, field=e.field) from None
            # name the cell file and its field; the URDF goes into the message
            field = "arm.flange_link" if e.field == "arm.flange_link" else "arm.urdf"
            raise _cell_error(cell, field, f"{src}: {e.message}") from e
        if arm.home is not None and len(arm.home) != chain.n:
            raise _cell_error(cell, "arm.home_rad",
                              f"expected {chain.n} joint angles (the movable joints of "
                              f"{src.name} up to {arm.flange_link!r}), got {len(arm.home)}")
        revolute = [j for j in chain.movable if j.kind in ("revolute", "continuous")]
        if len(revolute) < 6:
            raise _cell_error(
                cell, "arm.urdf", f"{src.name}: {len(revolute)} revolute joint(s) between the "
                f"base and {arm.flange_link!r}; expected 6 or more")
        if len(revolute) != chain.n:
            raise _cell_error(cell, "arm.urdf",
                              f"{src.name}: prismatic joints in the arm chain are not supported")
        self.chain: Chain = chain
        try:
            needle_chain = read_chain(src, "needle")
        except ConfigError:
            needle_chain = None
        if needle_chain is None:
            try:
                load_path = urdfgen.merge_head(src, arm.flange_link, self.T_flange_needle,
                                               tmp / "arm_with_head.urdf")
            except ValueError as e:
                raise _cell_error(cell, "arm.urdf", f"{src.name}: {e}") from e
        else:
            q0 = np.zeros(chain.n)
            if [j.name for j in needle_chain.movable] != chain.names:
                raise _cell_error(cell, "arm.flange_link", f"{src.name}: the needle link does "
                                                           f"not hang on {arm.flange_link!r}")
            T_fn = invert_transform(chain.forward(q0)) @ needle_chain.forward(q0)
            if np.abs(T_fn - self.T_flange_needle).max() > 1e-9:
                raise _cell_error(
                    cell, "arm.tool", f"{src.name} carries the sewing head with the needle at "
                    f"{np.round(T_fn[:3, 3], 6).tolist()} in {arm.flange_link!r}, but the cell's "
                    f"tool says {np.round(self.T_flange_needle[:3, 3], 6).tolist()} (and the "
                    f"rotations must match too)")
            load_path = src

        # ---- pybullet
        mode = p.DIRECT
        if gui:
            if os.environ.get("DISPLAY") or os.name == "nt":
                mode = p.GUI
            else:
                import warnings

                warnings.warn("no display: --gui ignored, running pybullet DIRECT", stacklevel=2)
        self.gui = mode == p.GUI
        # pybullet's C code prints to the terminal while connecting and loading: to the log
        try:
            with captured_output("pybullet connect and load"):
                self.client = p.connect(mode)
                try:
                    self._load(load_path, tmp, cell_file)
                except BaseException:
                    self.close()
                    raise
        except _PybulletLoadError as e:
            # what pybullet printed says why (its exception only says "Cannot load")
            from sewtwin.sim.quiet import last_output

            said = [m.strip() for m in re.split(r"b3\w+\[[^\]]*\]:|\n", last_output())
                    if m.strip() and "build time" not in m]
            why = f"; pybullet says: {' '.join(said)[:240]}" if said else ""
            raise _cell_error(cell, "arm.urdf", f"{e.message}{why}") from None

    # ------------------------------------------------------------------ loading
    def _load(self, arm_path: Path, tmp: Path, cell_file) -> None:
        p, c = self._p, self.client
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        p.setPhysicsEngineParameter(fixedTimeStep=self.time_step, physicsClientId=c)
        pos, quat = pose_from_transform(self.T_world_base)
        try:
            self.arm_id = p.loadURDF(str(arm_path), pos.tolist(), quat.tolist(),
                                     useFixedBase=True, flags=p.URDF_USE_INERTIA_FROM_FILE,
                                     physicsClientId=c)
        except p.error as e:
            raise _PybulletLoadError(f"pybullet cannot load the arm URDF {arm_path.name} "
                                     f"({e})", file=cell_file, field="arm.urdf") from e
        self.arm_joint_indices, self.arm_link_names = self._joint_map(self.arm_id)
        names = {v: k for k, v in self.arm_link_names.items()}
        self.flange_link_index = names[self.cell.arm.flange_link]
        self.needle_link_index = names["needle"]
        self.head_link_indices = [names[n] for n in ("needle", "head", "head_mount")]
        self._arm_q_index = [self.arm_joint_indices[n] for n in self.chain.names]
        # every non-fixed joint of the multibody (calculateJacobian/IK want them all)
        self.arm_movable = [j for j in range(p.getNumJoints(self.arm_id, physicsClientId=c))
                            if p.getJointInfo(self.arm_id, j, physicsClientId=c)[2]
                            != p.JOINT_FIXED]

        # ---- positioner generated for this cell's DH table and template
        parts, mount = template_geometry(self.cell, tmp, cell_file)
        ped = float(self.T_world_temp[2, 3])
        pos_urdf = tmp / "positioner.urdf"
        pos_urdf.write_text(urdfgen.positioner_urdf(
            self.cell.positioner.dh, self.cell.positioner.T_last_pbase,
            pedestal_height=max(ped, 0.01), template_parts=parts, mount=mount))
        pos, quat = pose_from_transform(self.T_world_temp)
        self.positioner_id = p.loadURDF(str(pos_urdf), pos.tolist(), quat.tolist(),
                                        useFixedBase=True, flags=p.URDF_USE_INERTIA_FROM_FILE,
                                        physicsClientId=c)
        pj, plinks = self._joint_map(self.positioner_id)
        m = self.cell.positioner.n_joints
        self.positioner_joint_indices = [pj[f"joint_{i + 1}"] for i in range(m)]
        self.pbase_link_index = {v: k for k, v in plinks.items()}["pbase"]

        # The needle goes through the fabric: no contact forces between it and the template
        # (the clearance check leaves this pair out for the same reason).
        p.setCollisionFilterPair(self.arm_id, self.positioner_id, self.needle_link_index,
                                 self.pbase_link_index, 0, physicsClientId=c)

        # ---- floor slab (top face at world z = 0)
        h = FLOOR_HALF_EXTENT
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=[h, h, 0.01], physicsClientId=c)
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=[h, h, 0.01],
                                  rgbaColor=[0.8, 0.8, 0.78, 1], physicsClientId=c)
        self.floor_id = p.createMultiBody(0, col, vis, [0, 0, -0.01], physicsClientId=c)
        # Motors off until a run asks for them: velocity motors with zero force.
        for body, joints in ((self.arm_id, self.arm_movable),
                             (self.positioner_id, self.positioner_joint_indices)):
            p.setJointMotorControlArray(body, joints, p.VELOCITY_CONTROL,
                                        forces=[0.0] * len(joints), physicsClientId=c)

    def _joint_map(self, body: int) -> tuple[dict[str, int], dict[int, str]]:
        p = self._p
        joints, links = {}, {-1: "__base__"}
        for j in range(p.getNumJoints(body, physicsClientId=self.client)):
            info = p.getJointInfo(body, j, physicsClientId=self.client)
            joints[info[1].decode()] = j
            links[j] = info[12].decode()
        return joints, links

    # ------------------------------------------------------------------ state
    def set_arm(self, q) -> None:
        """Put the arm at joint angles ``q`` (k,) in rad, chain order (no physics)."""
        q = np.asarray(q, dtype=float)
        if q.shape != (self.chain.n,):
            raise ValueError(f"Expected arm joints with shape ({self.chain.n},), got {q.shape}")
        for j, v in zip(self._arm_q_index, q):
            self._p.resetJointState(self.arm_id, j, float(v), 0.0, physicsClientId=self.client)

    def set_positioner(self, theta) -> None:
        """Put the positioner at joint angles ``theta`` (m,) in rad (no physics)."""
        th = np.asarray(theta, dtype=float)
        if th.shape != (len(self.positioner_joint_indices),):
            raise ValueError(f"Expected positioner joints with shape "
                             f"({len(self.positioner_joint_indices)},), got {th.shape}")
        for j, v in zip(self.positioner_joint_indices, th):
            self._p.resetJointState(self.positioner_id, j, float(v), 0.0,
                                    physicsClientId=self.client)

    def arm_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Current arm joint positions (k,) rad and velocities (k,) rad/s from pybullet."""
        st = self._p.getJointStates(self.arm_id, self._arm_q_index, physicsClientId=self.client)
        return np.array([s[0] for s in st]), np.array([s[1] for s in st])

    def positioner_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Current positioner joint positions (m,) rad and velocities (m,) rad/s."""
        st = self._p.getJointStates(self.positioner_id, self.positioner_joint_indices,
                                    physicsClientId=self.client)
        return np.array([s[0] for s in st]), np.array([s[1] for s in st])

    def link_pose(self, body: int, link: int) -> np.ndarray:
        """pybullet's forward kinematics of a URDF link frame, ``T_world_link`` (4, 4).

        Single precision inside pybullet's wheels (about 1e-7 relative).
        """
        p = self._p
        if link == -1:
            pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=self.client)
            T = np.eye(4)
            T[:3, :3] = np.reshape(p.getMatrixFromQuaternion(orn), (3, 3))
            T[:3, 3] = pos
            # the base position pybullet reports is the inertial frame's
            dyn = p.getDynamicsInfo(body, -1, physicsClientId=self.client)
            Ti = np.eye(4)
            Ti[:3, :3] = np.reshape(p.getMatrixFromQuaternion(dyn[4]), (3, 3))
            Ti[:3, 3] = dyn[3]
            return T @ invert_transform(Ti)
        ls = p.getLinkState(body, link, computeForwardKinematics=True,
                            physicsClientId=self.client)
        T = np.eye(4)
        T[:3, :3] = np.reshape(p.getMatrixFromQuaternion(ls[5]), (3, 3))
        T[:3, 3] = ls[4]
        return T

    def T_world_needle(self, q) -> np.ndarray:
        """Needle pose (4, 4) in world at arm joints ``q`` (k,), double precision (m)."""
        return self.T_world_base @ self.chain.forward(q) @ self.T_flange_needle

    def pybullet_T_world_needle(self) -> np.ndarray:
        """Needle pose (4, 4) in world from pybullet's FK of the current state (m)."""
        return self.link_pose(self.arm_id, self.flange_link_index) @ self.T_flange_needle

    def T_world_pbase(self, theta) -> np.ndarray:
        """Template frame (4, 4) in world at positioner joints ``theta`` (m,), double (m)."""
        from sewtwin.positioner import forward_kinematics

        pos = self.cell.positioner
        return self.T_world_temp @ forward_kinematics(pos.dh, np.asarray(theta, dtype=float),
                                                      pos.T_last_pbase)

    # ------------------------------------------------------------------ lifetime
    def close(self) -> None:
        """Disconnect from pybullet and remove the generated files (safe to call twice)."""
        client = getattr(self, "client", None)
        if client is not None:
            try:
                self._p.disconnect(physicsClientId=client)
            except self._p.error:
                pass
            self.client = None
        tmp = getattr(self, "_tmp", None)
        if tmp is not None:
            tmp.cleanup()
            self._tmp = None

    def __enter__(self) -> "Scene":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
