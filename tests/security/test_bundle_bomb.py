"""`refit artefact verify` against zip bombs (issue 20): refused from what the zip declares, before
anything is inflated, in milliseconds and without the memory the bomb asks for.

The bomb is a real deflate stream of 900 MB of zeros in one entry (about 0.9 MB on disk), written
from one flushed block repeated (seconds less than compressing 900 MB), so a reader that trusts it
inflates it all, as `verify` did before.
"""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import textwrap
import time
import zipfile
import zlib
from pathlib import Path

import pytest

from app.artefact.runtime import MAX_MEMBER_BYTES, MAX_MEMBERS, BundleError, read_verified

REPO = Path(__file__).resolve().parents[2]
INFLATED = 900 * 10**6
BLOCK = 10**6


def write_zip(path: Path, members: list[tuple[str, int, bytes, int, int]]) -> None:
    """A zip from precompressed members (name, method, data, crc32, uncompressed size), sizes as declared."""
    out, directory = bytearray(), bytearray()
    for name, method, data, crc, size in members:
        raw = name.encode()
        offset = len(out)
        out += struct.pack("<4sHHHHHIIIHH", b"PK\x03\x04", 20, 0, method, 0, 0x21, crc, len(data), size, len(raw), 0) + raw + data
        directory += struct.pack("<4sHHHHHHIIIHHHHHII", b"PK\x01\x02", 20, 20, 0, method, 0, 0x21, crc, len(data), size,
                                 len(raw), 0, 0, 0, 0, 0o644 << 16, offset) + raw
    end = struct.pack("<4sHHHHIIH", b"PK\x05\x06", 0, 0, len(members), len(members), len(directory), len(out), 0)
    path.write_bytes(bytes(out + directory + end))


def deflated_zeros(size: int) -> tuple[bytes, int]:
    """A raw deflate stream of `size` zero bytes (a multiple of BLOCK) and its crc32."""
    assert size % BLOCK == 0
    c = zlib.compressobj(9, zlib.DEFLATED, -15)
    block = c.compress(bytes(BLOCK)) + c.flush(zlib.Z_FULL_FLUSH)  # a full flush resets the state: blocks repeat
    end = zlib.compressobj(9, zlib.DEFLATED, -15).flush(zlib.Z_FINISH)
    crc, zeros = 0, bytes(BLOCK)
    for _ in range(size // BLOCK):
        crc = zlib.crc32(zeros, crc)
    return block * (size // BLOCK) + end, crc


@pytest.fixture(scope="module")
def stream() -> tuple[bytes, int]:
    """900 MB of zeros deflated (about 0.9 MB) and its crc32."""
    data, crc = deflated_zeros(INFLATED)
    assert zlib.decompressobj(-15).decompress(data[:20_000], 10 * BLOCK) == bytes(10 * BLOCK)  # it does inflate
    return data, crc


@pytest.fixture(scope="module")
def bomb(stream, tmp_path_factory) -> Path:
    """A bundle-shaped zip whose policy.onnx inflates to 900 MB, as its directory says."""
    manifest = json.dumps({"format": "refit-controller-bundle", "format_version": 1}).encode()
    path = tmp_path_factory.mktemp("bomb") / "controller.zip"
    write_zip(path, [("manifest.json", zipfile.ZIP_STORED, manifest, zlib.crc32(manifest), len(manifest)),
                     ("policy.onnx", zipfile.ZIP_DEFLATED, *stream, INFLATED)])
    return path


def _verify(bundle: Path) -> tuple[subprocess.CompletedProcess, int]:
    """`refit artefact verify BUNDLE` in a child of a small wrapper process; its peak RSS (KiB) from
    getrusage(RUSAGE_CHILDREN) in the wrapper, whose only child it is."""
    wrapper = textwrap.dedent(f"""
        import resource, subprocess, sys
        proc = subprocess.run([sys.executable, "-c", "from app.cli import main; main()", "artefact", "verify", {str(bundle)!r}],
                              capture_output=True, text=True, timeout=120)
        sys.stdout.write(proc.stdout)
        sys.stderr.write(proc.stderr)
        print("maxrss_kib", resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, file=sys.stderr)
        sys.exit(proc.returncode)
    """)
    proc = subprocess.run([sys.executable, "-c", wrapper], capture_output=True, text=True, cwd=REPO, timeout=180,
                          env={**os.environ, "COLUMNS": "400"})  # rich wraps at 80 columns otherwise
    rss = int(proc.stderr.rsplit("maxrss_kib", 1)[1])
    return proc, rss


def test_the_bomb_is_refused_in_milliseconds_before_inflating(bomb):
    assert bomb.stat().st_size < 1_000_000
    start = time.perf_counter()
    with pytest.raises(BundleError, match="policy.onnx declares 900,000,000 bytes uncompressed.*refused before inflating"):
        read_verified(bomb)
    assert time.perf_counter() - start < 0.2


def test_verify_exits_2_with_the_reason_and_little_memory(bomb, tmp_path):
    proc, rss_kib = _verify(bomb)
    assert proc.returncode == 2, proc.stderr
    assert "policy.onnx declares 900,000,000 bytes" in proc.stderr and "refused before inflating" in proc.stderr
    assert "Traceback" not in proc.stderr
    # the CLI itself (typer, rich, numpy, onnxruntime) is about 100 MB; inflating would add 900 MB
    baseline, base_rss = _verify(tmp_path / "absent.zip")
    assert baseline.returncode == 2
    assert rss_kib < base_rss + 50 * 1024, (rss_kib, base_rss)


def test_a_member_that_inflates_past_its_declared_size_is_refused(stream, tmp_path):
    """A lying directory (1000 bytes declared, the 900 MB stream inside): the read stops at the
    declared size, the CRC then differs, and nothing more is inflated."""
    path = tmp_path / "liar.zip"
    write_zip(path, [("policy.onnx", zipfile.ZIP_DEFLATED, *stream, 1000)])
    start = time.perf_counter()
    with pytest.raises(BundleError, match="Bad CRC-32 for file 'policy.onnx'"):
        read_verified(path)
    assert time.perf_counter() - start < 0.2


@pytest.mark.parametrize("case", ["ratio", "count", "member", "method", "duplicate"])
def test_declared_bounds(tmp_path, case):
    path = tmp_path / f"{case}.zip"
    if case == "ratio":  # 8 MB in 8 kB: under the size bounds, over the ratio bound
        data, crc = deflated_zeros(8 * BLOCK)
        write_zip(path, [("policy.onnx", zipfile.ZIP_DEFLATED, data, crc, 8 * BLOCK)])
        match = "would inflate .*x .*refused before inflating"
    elif case == "count":
        write_zip(path, [(f"f{i}", zipfile.ZIP_STORED, b"", 0, 0) for i in range(MAX_MEMBERS + 1)])
        match = f"declares {MAX_MEMBERS + 1} entries"
    elif case == "member":  # a stored member that declares more than the bound (and lies)
        write_zip(path, [("policy.onnx", zipfile.ZIP_STORED, b"x", zlib.crc32(b"x"), MAX_MEMBER_BYTES + 1)])
        match = "policy.onnx declares"
    elif case == "method":
        with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_LZMA) as zf:
            zf.writestr("policy.onnx", b"x" * 100)
        match = "compression method 14"
    else:
        write_zip(path, [("manifest.json", zipfile.ZIP_STORED, b"{}", zlib.crc32(b"{}"), 2)] * 2)
        match = "names manifest.json twice"
    with pytest.raises(BundleError, match=match):
        read_verified(path)


# Issue 31, item 7: the zip64 end record, the manifest's shape and depth, member names, missing fields.

ZIP64_ENTRIES = 1_200_000


def zip64_directory_bomb(path: Path, entries: int = ZIP64_ENTRIES) -> None:
    """A zip whose classic end record declares 1 entry (48 bytes of directory: under every bound) and
    whose zip64 end record, which zipfile reads instead whenever its locator is there, the `entries`
    entries that its directory really holds (56 MB: parsing them took 8.3 s and 503 MB)."""
    name = b"a"
    entry = struct.pack("<4sHHHHHHIIIHHHHHII", b"PK\x01\x02", 45, 45, 0, 0, 0, 0x21, 0, 0, 0, len(name), 0, 0, 0, 0,
                        0o644 << 16, 0) + name
    local = struct.pack("<4sHHHHHIIIHH", b"PK\x03\x04", 20, 0, 0, 0, 0x21, 0, 0, 0, len(name), 0) + name
    directory_bytes = len(entry) * entries
    record = struct.pack("<4sQHHIIQQQQ", b"PK\x06\x06", 44, 45, 45, 0, 0, entries, entries, directory_bytes, len(local))
    locator = struct.pack("<4sIQI", b"PK\x06\x07", 0, len(local) + directory_bytes, 1)
    end = struct.pack("<4sHHHHIIH", b"PK\x05\x06", 0, 0, 1, 1, len(entry), len(local), 0)
    with open(path, "wb") as f:
        f.write(local)
        f.write(entry * entries)
        f.write(record + locator + end)


def sha256_hex(data: bytes) -> str:
    import hashlib

    return hashlib.sha256(data).hexdigest()


def manifest_bundle(path: Path, manifest: object, members: dict[str, bytes] | None = None, raw: bytes | None = None) -> Path:
    """A bundle of `members` (default: a policy.onnx that verify does not load) with this manifest (or its
    raw bytes) and the manifest's correct digest: only what is under test is wrong."""
    members = {"policy.onnx": b"not an ONNX graph: verify does not load it"} if members is None else members
    text = raw if raw is not None else json.dumps(manifest).encode()
    digest = (sha256_hex(text) + "\n").encode()
    write_zip(path, [(n, zipfile.ZIP_STORED, d, zlib.crc32(d), len(d))
                     for n, d in {**members, "manifest.json": text, "manifest.sha256": digest}.items()])
    return path


def good_manifest(members: dict[str, bytes] | None = None) -> dict:
    """Every field that the runtime, inspect and run read, in shape (what build_bundle writes, smaller)."""
    from app.control.controller import ControllerConfig
    from app.presets import preset

    members = {"policy.onnx": b"not an ONNX graph: verify does not load it"} if members is None else members
    return {"format": "refit-controller-bundle", "format_version": 1,
            "files": {n: sha256_hex(d) for n, d in members.items()},
            "object": preset("A", 1).assembly.to_dict(),
            "gains": {"x": 8e-5, "y": 8e-5, "z": 4.8e-7, "alpha": 0.08, "beta": 0.08, "gamma": 0.0555},
            "controller": ControllerConfig().to_dict(), "observation": {"divide_by": [1.0] * 12},
            "policy": {"kind": "learned"}, "environment": {"max_steps": 400}, "lineage": {"sources": ["A1"]},
            "evaluation": {"success_rate": 1.0, "starts": 3, "mean_force_n": 0.5}}


@pytest.fixture(scope="module")
def zip64_bomb(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("zip64") / "controller.zip"
    zip64_directory_bomb(path)
    return path


def test_the_zip64_record_is_checked_before_zipfile_reads_the_directory(zip64_bomb, tmp_path):
    """Before: the classic record's 1 entry passed, zipfile parsed the 1.2M entries of the zip64 record
    (8.3 s, 503 MB), then the count was refused. Now refused from the record itself."""
    start = time.perf_counter()
    with pytest.raises(BundleError, match=r"\(zip64 end record\): declares 1,200,000 entries"):
        read_verified(zip64_bomb)
    assert time.perf_counter() - start < 0.2
    proc, rss_kib = _verify(zip64_bomb)
    assert proc.returncode == 2 and "declares 1,200,000 entries" in proc.stderr and "Traceback" not in proc.stderr
    baseline, base_rss = _verify(tmp_path / "absent.zip")
    assert rss_kib < base_rss + 50 * 1024, (rss_kib, base_rss)


def _cli(monkeypatch, *args: str):
    """`refit ARGS` in this process (a subprocess per case would cost a second of CPU each)."""
    from typer.testing import CliRunner

    from app.cli import app
    from app.cli._common import err_console

    monkeypatch.setattr(err_console, "width", 400)  # rich wraps at 80 columns otherwise
    return CliRunner().invoke(app, list(args))


def _refused(result) -> str:
    """The message of a clean refusal: exit 2, no exception but the exit's."""
    assert result.exit_code == 2 and isinstance(result.exception, SystemExit), (result.exit_code, result.exception, result.output)
    assert "Traceback" not in result.output
    return result.output


def test_a_bundle_with_every_field_verifies_inspects_and_runs_up_to_loading_its_policy(tmp_path, monkeypatch):
    """The yardstick of the cases below: the same bundle, nothing wrong, passes verify and inspect; run
    gets as far as loading policy.onnx (not a graph here) and refuses that cleanly."""
    bundle = manifest_bundle(tmp_path / "good.zip", good_manifest())
    ok = _cli(monkeypatch, "artefact", "verify", str(bundle))
    assert ok.exit_code == 0 and "ok" in ok.output, ok.output
    shown = _cli(monkeypatch, "artefact", "inspect", str(bundle))
    assert shown.exit_code == 0 and "10.0 ms" in shown.output, shown.output
    assert "policy.onnx does not load" in _refused(_cli(monkeypatch, "artefact", "run", str(bundle), "--episodes", "1"))


@pytest.mark.parametrize("case", ["list", "deep", "deep999", "digits", "no controller", "no object name",
                                  "controller type", "unknown controller field", "gains", "schedule", "divide_by",
                                  "files not hex", "object geometry", "environment"])
def test_a_manifest_of_the_wrong_shape_is_refused_with_exit_2_naming_the_problem(tmp_path, monkeypatch, case):
    manifest, raw = good_manifest(), None
    if case == "list":
        manifest, expected = [manifest], "manifest.json: (manifest): must be a JSON object, got a list"
    elif case == "deep":  # before: a RecursionError traceback, exit 1
        raw, expected = b"[" * 100_000 + b"]" * 100_000, "nested deeper than 32 levels"
    elif case == "deep999":  # under the parser's own recursion limit: the depth bound refuses it
        raw, expected = b"[" * 999 + b"]" * 999, "nested deeper than 32 levels"
    elif case == "digits":  # json.loads raises a ValueError for integers of over 4,300 digits
        raw, expected = b'{"format": ' + b"1" * 5000 + b"}", "not valid JSON"
    elif case == "no controller":  # before: verified "ok", then inspect and run crashed with a KeyError
        del manifest["controller"]
        expected = "controller: missing"
    elif case == "no object name":
        del manifest["object"]["name"]
        expected = "object.name: missing"
    elif case == "controller type":
        manifest["controller"]["control_period_s"] = "10 ms"
        expected = "controller.control_period_s: must be a finite number, got '10 ms'"
    elif case == "unknown controller field":
        manifest["controller"]["feed_sped_m_per_s"] = 0.01
        expected = "controller.feed_sped_m_per_s: unknown field"
    elif case == "gains":
        manifest["gains"]["z"] = -1.0
        expected = "gains.z: must be positive"
    elif case == "schedule":
        manifest["policy"] = {"kind": "schedule", "schedule": {"parameters": {}}}
        expected = "policy.schedule.parameters.contact_lateral: missing"
    elif case == "divide_by":
        manifest["observation"]["divide_by"] = [1.0] * 11
        expected = "observation.divide_by: must be a list of 12 items"
    elif case == "files not hex":
        manifest["files"]["policy.onnx"] = "[bold]x[/]"  # a refusal that quotes it is not rich markup either
        expected = "files.policy.onnx: must be a sha256 (64 lower-case hex digits), got '[bold]x[/]'"
    elif case == "object geometry":
        manifest["object"]["clearance_mm"] = "tight"
        expected = "manifest.json: object.clearance_mm: Input should be a valid number"
    else:
        manifest["environment"]["max_steps"] = 1.5
        expected = "environment.max_steps: must be an integer, got 1.5"
    bundle = manifest_bundle(tmp_path / "bad.zip", manifest, raw=raw)
    for command in ("verify", "inspect", "run"):
        said = _refused(_cli(monkeypatch, "artefact", command, str(bundle)))
        assert expected in said, (command, said)


@pytest.mark.parametrize("name", ["../../x", "/tmp/x", "refit_runtime/../../x", "..\\x", "C:/x", "a//b", "x\x1b[2J"])
def test_a_path_like_member_name_is_refused(tmp_path, monkeypatch, name):
    """Before: `../../x` and `/tmp/x`, listed in the manifest with their digests, verified "ok"."""
    members = {"policy.onnx": b"policy", name: b"x"}
    bundle = manifest_bundle(tmp_path / "names.zip", good_manifest(members), members)
    said = _refused(_cli(monkeypatch, "artefact", "verify", str(bundle)))
    assert f"member {name!r} refused: its name" in said, said
    with pytest.raises(BundleError, match="refused: its name"):
        read_verified(bundle)
