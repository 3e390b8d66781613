"""Run a reconfigured controller from its bundle, with numpy and onnxruntime only.

    from app.artefact.runtime import Controller
    ctrl = Controller.load("controller.zip")        # verifies every digest and the format version
    ctrl.reset()
    dr = ctrl.step(pose, wrench)                    # TCP increment for one control period
    ctrl.report()                                   # step 17: what the tare and the supervisor did

A manifest with a `tare` block makes the first `tare.samples` steps of an insertion the tare: the robot
must be still in free space, `step` returns zero increments and averages the readings (the sensor's bias,
subtracted from every later reading). A `supervisor` block runs the safety supervisor between the policy
and the compliance law (app/control/supervisor.py: it only lowers gains), and a schedule policy is then
evaluated with `GainSchedule` on the normalised observation, the service's own code, so that the
increments are the service's evaluation's to the bit (the ONNX graph is still checked against it at
load). Bundles without these blocks run as before.

`step` is the whole MHCC step of app/control/controller.py (depth estimate, DO, adaptive compliance
law with the policy's revision factors, DS, feed, saturation); the ONNX policy maps the raw
observation [TCP pose, gravity-compensated wrench] to revision factors, with the normalisation and
clipping inside the graph. This module and app/control/controller.py import nothing but numpy,
onnxruntime and the standard library: an integrator can copy the two files next to the bundle.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import struct
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import onnxruntime as ort

from app.artefact.manifest import (  # noqa: F401 - FORMAT, FORMAT_VERSION and POLICY_ONNX are read from here too
    FORMAT, FORMAT_VERSION, MAX_MANIFEST_BYTES, POLICY_ONNX, ManifestError, member_name_problem, parse,
)
from app.control.controller import ControllerConfig, MHCCController, ObservationScale, decouple, observe
from app.control.supervisor import SafetyConfig, SafetyLayer, SupervisorError, supervised_step

MANIFEST = "manifest.json"
#: sha256 (hex) of manifest.json's exact bytes: the manifest lists every other file's digest, and this
#: member covers the manifest itself, so a changed byte anywhere in the bundle is caught
MANIFEST_DIGEST = "manifest.sha256"
ONNX_INPUT = "observation"
ONNX_OUTPUT = "revision_factors"


class BundleError(ValueError):
    """A bundle that cannot be trusted or read: tampered, truncated, or of an unknown format."""


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


#: Bounds on what a bundle may declare, checked against its central directory before anything is
#: inflated (a 408 kB zip that inflates to 900 MB was refused only after inflating it). A bundle holds
#: 6-8 members; its largest, policy.onnx or a safetensors file, is under 5 MiB for the largest network
#: the registry accepts (2^20 parameters, app/registry/agent_layout.py).
MAX_BUNDLE_BYTES = 64 << 20
MAX_MEMBERS = 32
MAX_MEMBER_BYTES = 32 << 20
MAX_TOTAL_BYTES = 64 << 20
#: Deflate squeezes JSON and text 5-20x and float weights hardly at all; a member above RATIO_FLOOR that
#: claims more than MAX_RATIO is a bomb, not a controller.
MAX_RATIO = 100
RATIO_FLOOR = 1 << 20
_END_RECORD = struct.Struct("<4sHHHHIIH")  # the zip's end of central directory record
#: zip64's end of central directory locator (right before the end record) and its record (right before
#: the locator, without extensible data: where Python's zipfile reads them)
_ZIP64_LOCATOR = struct.Struct("<4sIQI")
_ZIP64_RECORD = struct.Struct("<4sQHHIIQQQQ")
#: a central directory entry takes 46 bytes and a name; a bundle's names are short
MAX_DIRECTORY_BYTES = MAX_MEMBERS * 1024


def _end_record_at(data: bytes) -> int:
    """Where the end record starts in `data` (the file's last bytes), found as zipfile finds it: at the
    very end when there is no comment, else the last signature in the tail; -1 when there is none."""
    at = len(data) - _END_RECORD.size
    if at >= 0 and data[at:at + 4] == b"PK\x05\x06" and data[-2:] == b"\x00\x00":
        return at
    at = data.rfind(b"PK\x05\x06")
    return at if at >= 0 and len(data) - at >= _END_RECORD.size else -1


def _check_declared(entries: int, directory_bytes: int, where: str) -> None:
    if entries > MAX_MEMBERS or directory_bytes > MAX_DIRECTORY_BYTES:
        raise BundleError(f"{where}: declares {entries:,} entries in {directory_bytes:,} bytes of directory; a bundle "
                          f"has at most {MAX_MEMBERS} (refused before reading them)")


def _check_directory(fp: BinaryIO, where: str) -> None:
    """The bundle's size and what its end records declare (entries, directory size), before zipfile
    parses the directory: a directory of a million entries costs seconds and memory to parse.
    zipfile takes the zip64 record's figures whenever the zip64 locator is there (the classic
    record's may then be the 0xFFFF markers), so those are the ones checked then."""
    size = fp.seek(0, io.SEEK_END)
    if size > MAX_BUNDLE_BYTES:
        raise BundleError(f"{where}: {size:,} bytes; a bundle may have at most {MAX_BUNDLE_BYTES:,}")
    zip64 = _ZIP64_LOCATOR.size + _ZIP64_RECORD.size
    tail = min(size, zip64 + _END_RECORD.size + 0xFFFF)  # the records, then a comment of at most 64 KiB
    fp.seek(size - tail)
    data = fp.read(tail)
    at = _end_record_at(data)
    if at < 0:
        raise BundleError(f"{where}: not a readable bundle (no zip directory)")
    locator = at - _ZIP64_LOCATOR.size
    if locator >= 0 and data[locator:locator + 4] == b"PK\x06\x07":
        if locator < _ZIP64_RECORD.size or data[at - zip64:at - zip64 + 4] != b"PK\x06\x06":
            raise BundleError(f"{where}: not a readable bundle (a zip64 locator without its record)")
        record = _ZIP64_RECORD.unpack_from(data, at - zip64)
        on_this_disk, total, directory_bytes = record[6], record[7], record[8]
        _check_declared(max(on_this_disk, total), directory_bytes, f"{where} (zip64 end record)")
    else:
        _, _, _, _, entries, directory_bytes, _, _ = _END_RECORD.unpack_from(data, at)
        _check_declared(entries, directory_bytes, where)
    fp.seek(0)


def _check_members(infos: list[zipfile.ZipInfo], where: str) -> None:
    """Every member's declared size, compression and ratio, against the bounds, before inflating one."""
    if len(infos) > MAX_MEMBERS:
        raise BundleError(f"{where}: {len(infos)} entries; a bundle has at most {MAX_MEMBERS}")
    for info in infos:  # first: the messages below show names
        problem = member_name_problem(info.orig_filename.removesuffix("/") if info.is_dir() else info.orig_filename)
        if problem:
            raise BundleError(f"{where}: member {info.orig_filename!r} refused: its name {problem}")
    names = [i.filename for i in infos]
    if len(set(names)) != len(names):
        raise BundleError(f"{where}: names {sorted({n for n in names if names.count(n) > 1})[0]} twice")
    total = 0
    for info in infos:
        if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
            raise BundleError(f"{where}: {info.filename} uses compression method {info.compress_type}; a bundle is stored or deflated")
        if info.file_size > MAX_MEMBER_BYTES:
            raise BundleError(f"{where}: {info.filename} declares {info.file_size:,} bytes uncompressed; a bundle member "
                              f"may have at most {MAX_MEMBER_BYTES:,} (refused before inflating)")
        if info.filename == MANIFEST and info.file_size > MAX_MANIFEST_BYTES:
            raise BundleError(f"{where}: {MANIFEST} declares {info.file_size:,} bytes; a manifest may have at most "
                              f"{MAX_MANIFEST_BYTES:,} (refused before inflating)")
        ratio = info.file_size / max(info.compress_size, 1)
        if info.file_size > RATIO_FLOOR and ratio > MAX_RATIO:
            raise BundleError(f"{where}: {info.filename} would inflate {ratio:,.0f}x ({info.compress_size:,} -> "
                              f"{info.file_size:,} bytes); at most {MAX_RATIO}x is accepted (refused before inflating)")
        total += info.file_size
    if total > MAX_TOTAL_BYTES:
        raise BundleError(f"{where}: declares {total:,} bytes uncompressed in all; a bundle may have at most "
                          f"{MAX_TOTAL_BYTES:,} (refused before inflating)")


def _inflate(zf: zipfile.ZipFile, info: zipfile.ZipInfo, where: str) -> bytes:
    """One member, read to at most its declared size (+1 to notice a member that inflates past it)."""
    with zf.open(info) as f:
        data = f.read(info.file_size + 1)
    if len(data) != info.file_size:
        raise BundleError(f"{where}: damaged bundle ({info.filename} inflates to other than its declared {info.file_size:,} bytes)")
    return data


def read_verified(path: str | Path | BinaryIO) -> tuple[dict[str, Any], dict[str, bytes]]:
    """The manifest and every file of a bundle, after checking the format and each file's sha256.

    What the zip declares (size, entries, each member's size and compression ratio) is checked against
    the bounds above before anything is inflated, and each member is inflated to at most its declared
    size, so a zip bomb costs milliseconds and no memory."""
    where = str(path) if isinstance(path, (str, Path)) else "bundle"
    try:
        with contextlib.ExitStack() as stack:
            fp = stack.enter_context(open(path, "rb")) if isinstance(path, (str, Path)) else path
            _check_directory(fp, where)
            zf = stack.enter_context(zipfile.ZipFile(fp))
            _check_members(zf.infolist(), where)
            files = {i.filename: _inflate(zf, i, where) for i in zf.infolist() if not i.is_dir()}
    except BundleError:
        raise
    except (zipfile.BadZipFile, OSError, zipfile.LargeZipFile) as exc:
        raise BundleError(f"{where}: not a readable bundle ({exc})") from None
    except Exception as exc:  # zlib errors and CRC mismatches of a damaged member
        raise BundleError(f"{where}: damaged bundle ({exc})") from None
    if MANIFEST not in files or MANIFEST_DIGEST not in files:
        raise BundleError(f"{path}: no {MANIFEST} or {MANIFEST_DIGEST}")
    if files[MANIFEST_DIGEST].strip() != sha256(files[MANIFEST]).encode():
        raise BundleError(f"{path}: {MANIFEST} was changed (its sha256 does not match {MANIFEST_DIGEST})")
    try:
        manifest = parse(files[MANIFEST])
    except ManifestError as exc:
        raise BundleError(f"{path}: {MANIFEST}: {exc}") from None
    digests = manifest["files"]
    extra = sorted(set(files) - set(digests) - {MANIFEST, MANIFEST_DIGEST})
    if extra:
        raise BundleError(f"{path}: files not listed in the manifest: {', '.join(extra)}")
    for name, digest in digests.items():
        if name not in files:
            raise BundleError(f"{path}: {name} is missing")
        actual = sha256(files[name])
        if actual != digest:
            raise BundleError(f"{path}: {name} was changed (sha256 {actual}, manifest says {digest})")
    return manifest, files


@dataclass
class Controller:
    """A loaded bundle: the MHCC controller with its ONNX policy."""

    manifest: dict[str, Any]
    session: ort.InferenceSession
    mhcc: MHCCController
    #: step 17: the tare and the supervisor of the manifest's `tare` / `supervisor` blocks (None: neither)
    safety: SafetyLayer | None = None
    #: a schedule policy evaluated in numpy (with a safety block), else None (the ONNX graph)
    schedule: Any = None
    _obs_scale: Any = field(default=None, repr=False)
    _steps: int = field(default=0, repr=False)

    @classmethod
    def load(cls, path: str | Path, supervisor: bool = True) -> "Controller":
        """Load and verify a bundle; `supervisor=False` switches its supervisor off (for comparison:
        `refit artefact run --no-supervisor`), the tare stays."""
        manifest, files = read_verified(path)
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1  # one small MLP per control period: threads only add latency
        opts.inter_op_num_threads = 1
        try:
            session = ort.InferenceSession(files[POLICY_ONNX], sess_options=opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # noqa: BLE001 - onnxruntime raises its own types
            raise BundleError(f"{path}: {POLICY_ONNX} does not load ({exc})") from None
        cfg = ControllerConfig.from_dict(manifest["controller"])
        gains = [manifest["gains"][k] for k in ("x", "y", "z", "alpha", "beta", "gamma")]
        ctrl = cls(manifest=manifest, session=session, mhcc=MHCCController(gains, cfg))
        if (manifest.get("policy") or {}).get("kind") == "schedule":
            ctrl._check_schedule(path)
        try:
            safety = SafetyConfig.from_dict({k: manifest[k] for k in ("supervisor", "tare") if k in manifest})
        except SupervisorError as exc:
            raise BundleError(f"{path}: manifest {exc}") from None
        if safety.active:
            ctrl.safety = SafetyLayer(cfg, safety, supervisor_enabled=supervisor)
            if (manifest.get("policy") or {}).get("kind") == "schedule":
                from app.control.schedule import GainSchedule

                ctrl.schedule = GainSchedule.from_dict(manifest["policy"]["schedule"])
                ctrl._obs_scale = ObservationScale.from_dict(manifest["observation_scale"])
        return ctrl

    def _check_schedule(self, path: Any) -> None:
        """A schedule bundle: its parameters inside their stable bounds, and the ONNX graph computing that
        schedule (probed across the force threshold), so that neither can be changed without the other."""
        from app.control.schedule import GainSchedule, ScheduleError

        try:
            schedule = GainSchedule.from_dict(self.manifest["policy"]["schedule"])
        except (ScheduleError, KeyError, TypeError) as exc:
            raise BundleError(f"{path}: manifest policy.schedule: {exc}") from None
        divisors = np.asarray(self.manifest["observation"]["divide_by"], float)
        force = np.linspace(0.0, 4.0 * (schedule.threshold_n + schedule.width_n), 64)
        obs = np.zeros((64, 12))
        obs[:, 6] = force / schedule.force_unit_n
        got = self.policy((obs * divisors).astype(np.float32))
        want = np.stack([schedule.action(o) for o in obs])
        if not np.allclose(got, want, atol=1e-5):
            raise BundleError(f"{path}: policy.onnx does not compute the manifest's schedule "
                              f"(largest difference {np.max(np.abs(got - want)):.3g})")

    @property
    def config(self) -> ControllerConfig:
        return self.mhcc.config

    def reset(self) -> None:
        """Forget the previous step, the wrench filter's state, the tare and the supervisor's history:
        call it before each insertion."""
        self.mhcc.reset()
        self._steps = 0
        if self.safety is not None:
            self.safety.reset()

    @property
    def taring(self) -> bool:
        """Whether the next `step` is one of the tare's (the robot must be still in free space)."""
        return self.safety is not None and self.safety.taring

    def report(self) -> dict:
        """What the runtime did in this insertion: control steps, the tare's offset and the supervisor's
        events (period, time, reason, scales before and after), JSON-ready."""
        if self.safety is None:
            return {"steps": self._steps, "tare_offset": None, "tare_samples": 0, "supervisor": None}
        return {"steps": self._steps, **self.safety.report()}

    def observation(self, pose: np.ndarray, wrench: np.ndarray) -> np.ndarray:
        """The raw observation the policy takes: TCP pose (6) and the gravity-compensated wrench (6)
        (unfiltered: `step` passes the controller's filtered reading instead)."""
        dec = decouple(np.asarray(pose, float), wrench, self.mhcc.config)
        return np.concatenate([np.asarray(pose, float), dec.wrench_comp]).astype(np.float32)

    def policy(self, observation: np.ndarray) -> np.ndarray:
        """Revision factors a in [-1, 1]^6 for one raw observation (12,) or a batch (N, 12)."""
        obs = np.asarray(observation, np.float32)
        single = obs.ndim == 1
        out = self.session.run([ONNX_OUTPUT], {ONNX_INPUT: obs[None] if single else obs})[0]
        return out[0] if single else out

    def step(self, pose, wrench) -> np.ndarray:
        """One control period: TCP pose [x, y, z, th_x, th_y, th_z] (hole frame, m, rad) and the wrist
        wrench [F, M] (sensor frame, N, N m) -> TCP increment (6), saturated."""
        if self.safety is None:
            self._steps += 1
            dec = self.mhcc.read(pose, wrench)  # the controller's low-pass sees each reading once
            obs = np.concatenate([np.asarray(pose, float), dec.wrench_comp]).astype(np.float32)
            return self.mhcc.step(pose, wrench, self.policy(obs), decoupled=dec)
        if self.safety.taring:  # still, in free space: the reading goes to the tare, the robot holds
            self.safety.add_tare_reading(pose, wrench)
            if not self.safety.taring:
                self.mhcc.reset()
                self.mhcc.wrench_offset = self.safety.tare_offset
            return np.zeros(6)
        pose = np.asarray(pose, float)
        dec = self.mhcc.read(pose, wrench)
        if self.schedule is not None:  # the service's own evaluation of the schedule (numpy, float64)
            action = self.schedule.action(observe(pose, dec.wrench_comp, self.mhcc.config.depth_m, self._obs_scale))
        else:
            action = self.policy(np.concatenate([pose, dec.wrench_comp]).astype(np.float32))
        self._steps += 1
        return supervised_step(self.mhcc, self.safety, pose, dec, action)

    @property
    def gains_effective(self) -> np.ndarray:
        """K_eff of the last step."""
        return self.mhcc.last_gains_eff


def load_bytes(data: bytes, supervisor: bool = True) -> Controller:
    """`Controller.load` for a bundle held in memory (e.g. downloaded from the registry)."""
    return Controller.load(io.BytesIO(data), supervisor=supervisor)  # type: ignore[arg-type]
