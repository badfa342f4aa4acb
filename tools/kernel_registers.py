"""Registers and spills per thread of each Warp kernel in a module, as ptxas assigns them for a
CUDA architecture, without a GPU: Warp writes the module's PTX (NVRTC needs no driver), and
``ptxas -v`` reports each kernel's registers, stack frame and spill traffic. Occupancy falls
as registers rise (65,536 a streaming multiprocessor), and spills go to local memory, so this
reads a kernel's GPU cost where no GPU is at hand. Usage (``ptxas`` from the CUDA toolkit on PATH):

    python tools/kernel_registers.py nlimb.kernels.contact [--arch 90]
"""

import argparse
import importlib
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import warp as wp

wp.config.quiet = True  # the report is the output


def ptxas_version() -> tuple[int, int]:
    out = subprocess.run(["ptxas", "--version"], capture_output=True, text=True, check=True).stdout
    major, minor = re.search(r"release (\d+)\.(\d+)", out).groups()
    return int(major), int(minor)


def kernel_resources(module_name: str, arch: int) -> dict[str, dict[str, int]]:
    """{kernel name: {registers, stack, spill_stores, spill_loads}} of the module's forward kernels."""
    wp.init()
    module = importlib.import_module(module_name)
    with tempfile.TemporaryDirectory() as tmp:
        (ptx,) = [p for p in wp.compile_aot_module(module, device=None, arch=arch, module_dir=tmp, use_ptx=True)
                  if p.suffix == ".ptx"]
        text = ptx.read_text(errors="replace").replace("\0", "")
        # NVRTC may be newer than ptxas: CUDA 12.x/13.x ptxas reads PTX ISA 8.x/9.0 (major - 4).
        major, minor = ptxas_version()
        text = re.sub(r"^\.version \d+\.\d+", f".version {major - 4}.{minor}", text, count=1, flags=re.M)
        src = Path(tmp) / "module.ptx"
        src.write_text(text)
        log = subprocess.run(["ptxas", f"-arch=sm_{arch}", "-v", str(src), "-o", str(Path(tmp) / "module.cubin")],
                             capture_output=True, text=True)
    if log.returncode != 0:
        raise RuntimeError(log.stderr.strip().splitlines()[-1])
    found, name = {}, None
    for line in log.stderr.splitlines():
        if m := re.search(r"Compiling entry function '(\w+?)_[0-9a-f]{8}_cuda_kernel_forward'", line):
            name = m.group(1)
            found[name] = {}
        elif name and (m := re.search(r"(\d+) bytes stack frame, (\d+) bytes spill stores, (\d+) bytes spill loads", line)):
            found[name].update(stack=int(m.group(1)), spill_stores=int(m.group(2)), spill_loads=int(m.group(3)))
        elif name and (m := re.search(r"Used (\d+) registers", line)):
            found[name]["registers"] = int(m.group(1))
            name = None
    return found


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("module", help="a Python module of Warp kernels, e.g. nlimb.kernels.contact")
    p.add_argument("--arch", type=int, default=90, help="CUDA architecture (90: H100/H200)")
    args = p.parse_args(argv)
    if shutil.which("ptxas") is None:
        print("kernel_registers: ptxas not found on PATH (it comes with the CUDA toolkit)", file=sys.stderr)
        return 2
    try:
        found = kernel_resources(args.module, args.arch)
    except (ImportError, RuntimeError) as err:
        print(f"kernel_registers: {args.module}: {err}", file=sys.stderr)
        return 2
    print(f"{args.module}, sm_{args.arch}: registers a thread, stack frame and spills [bytes]")
    for name, r in found.items():
        print(f"  {name:32s} {r.get('registers', 0):4d} registers  stack {r.get('stack', 0):4d}  "
              f"spill stores {r.get('spill_stores', 0):4d}  loads {r.get('spill_loads', 0):4d}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
