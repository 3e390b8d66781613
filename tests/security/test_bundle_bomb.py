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
