#!/usr/bin/env bash
# Builds what a GPU call carries (the lent machine has no mujoco, mujoco-mjx, brax and no network;
# ../shared/notes/gpu-machine.md): .whl/ (the pinned wheels, slimmed) and .assets/ (the
# gymnasium-robotics Fetch assets), both git-ignored through .git/info/exclude, then checks that the
# working tree plus both stays under the device's 64 MiB.  scripts/gpu_bench.sh installs .whl/ and
# points HID_FETCH_ASSETS at .assets/.
#   bash scripts/device_carry.sh          # PYTHON=... to use another interpreter (needs pip, network)
# The wheels are slimmed because the tracked tree (benchmarks/results/ mostly) leaves ~38 MiB: the
# mujoco wheel's mujoco/experimental/ (studio viewer, dear_imgui, implot, web client) and mujoco-mjx's
# test_data/ are not imported by anything here, and dropping them saves ~15 MiB.
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-python3}"
# mujoco / mujoco-mjx as pyproject.toml pins them (the GPU must run what the tests ran); the rest as
# last tested on the GPU image (brax within pyproject's range)
MUJOCO=$("$PY" -c "import tomllib; deps = tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']
print(' '.join(d for d in deps if d.startswith(('mujoco==', 'mujoco-mjx=='))))")
WHEELS="$MUJOCO brax==0.14.2 trimesh==5.2.5 etils==1.15.0 glfw PyOpenGL absl-py ml_collections fsspec zipp
  websockets jaxopt tensorboardx"
for p in /.whl/ /.assets/; do grep -qxF "$p" .git/info/exclude 2>/dev/null || echo "$p" >> .git/info/exclude; done

rm -rf .whl && mkdir -p .whl
# shellcheck disable=SC2086
"$PY" -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
  --platform manylinux2014_x86_64 -d .whl $WHEELS
"$PY" - <<'EOF'
"""Rewrite the mujoco / mujoco-mjx wheels without the folders nothing here imports (their RECORD
lines too, so pip installs them as complete wheels)."""
import glob, os, zipfile

DROP = ("mujoco/experimental/", "mujoco/mjx/test_data/")
for path in glob.glob(".whl/mujoco-*.whl") + glob.glob(".whl/mujoco_mjx-*.whl"):
    slim = path + ".slim"
    with zipfile.ZipFile(path) as src, zipfile.ZipFile(slim, "w", zipfile.ZIP_DEFLATED) as dst:
        for info in src.infolist():
            if info.filename.startswith(DROP):
                continue
            data = src.read(info)
            if info.filename.endswith(".dist-info/RECORD"):
                data = b"".join(line for line in data.splitlines(keepends=True)
                                if not line.startswith(tuple(d.encode() for d in DROP)))
            dst.writestr(info, data)
    before, after = os.path.getsize(path), os.path.getsize(slim)
    os.replace(slim, path)
    print(f"{os.path.basename(path)}: {before / 2**20:.1f} -> {after / 2**20:.1f} MiB")
EOF

rm -rf .assets && mkdir -p .assets/stls
A=$("$PY" -c "import importlib.util, os; s = importlib.util.find_spec('gymnasium_robotics'); print(os.path.join(os.path.dirname(s.origin), 'envs', 'assets'))")
cp -r "$A/fetch" "$A/textures" "$A/LICENSE.md" .assets/ && cp -r "$A/stls/fetch" .assets/stls/

# The device copies tracked files, untracked files git does not ignore, and the carried paths.
"$PY" - <<'EOF'
import os, subprocess
listed = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
                        capture_output=True, check=True).stdout.split(b"\0")
tree = sum(os.path.getsize(p) for p in listed if p and os.path.isfile(p))
carry = sum(os.path.getsize(os.path.join(d, f)) for top in (".whl", ".assets") for d, _, fs in os.walk(top) for f in fs)
limit = 64 * 2**20
print(f"working tree {tree / 2**20:.1f} MiB + carry {carry / 2**20:.1f} MiB = {(tree + carry) / 2**20:.1f} MiB "
      f"of the device's {limit / 2**20:.0f}")
if tree + carry > limit:
    raise SystemExit("over the device's limit: carry less, or move large results out of the tree")
EOF
