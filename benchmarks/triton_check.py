"""The torch backend's Triton kernels (kernels/triton_runtime.py) compiled ahead of time for a
GPU target, with no GPU: each kernel's registers and spills as ptxas reports them.

Triton's interpreter (how the tests run the kernels on a CPU) checks what they compute,
not that they compile, nor what they cost in registers: this does both, on the machine's
CPU, with the ptxas that Triton bundles. The tests run it in a subprocess (the
interpreter must be off); before a GPU session it is a quick look at what a change did to
the kernels:

    python benchmarks/triton_check.py [--arch 90] [--dtype float32] [--json]

Each kernel is compiled with the argument types of its launch for a runtime of ``dtype``
and the compile-time sizes of the quick asset's model (K 32, hidden 128, 8 corner triples
a weld id, 4 x 4 VQ blocks), at the launch's warps.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

SIZES = {"K": 32, "KP": 32, "H": 128, "N_HID": 1, "MAXF": 8, "B": 4}
STORAGE = {"float32": "fp32", "float16": "fp16", "bfloat16": "bf16"}


def launch_specs(dtype: str) -> list[tuple[str, int, dict, dict]]:
    """(kernel name, warps, argument types, compile-time constants) of each launch."""
    from swishbench.kernels import triton_runtime as tk

    s = "*" + STORAGE[dtype]
    ints = dict.fromkeys(("players", "n_verts", "K", "n_keys", "height", "width", "nby", "nbx"), "i32")
    floats = dict.fromkeys(("cx", "cy", "cz", "drama", "scale", "decay", "edge_scale"), "fp32")
    common = {**ints, **floats, "weld": "*i32", "adj": "*i32", "vq": "*i32", "index": "*i64"}
    mlp = dict.fromkeys(("w_in", "b_in", "w_hid", "b_hid", "w_out", "b_out", "scratch_a", "scratch_b", "out"), s)
    return [
        ("_infer_kernel", 4, {**common, **mlp}, {"N_HID": SIZES["N_HID"], "H": SIZES["H"], "KP": SIZES["KP"],
                                                  "BLOCK_P": tk.BLOCK_PLAYERS, "BN": tk.BLOCK_N, "ACT": 1}),
        ("_skin_kernel", tk.DEFORM_WARPS, {**common, "weights": s, "offsets": s},
         {"K": SIZES["K"], "BLOCK_P": tk.BLOCK_PLAYERS, "BLOCK_V": tk.BLOCK_VERTS}),
        ("_normals_kernel", tk.DEFORM_WARPS, {**common, "normals": s},
         {"MAXF": SIZES["MAXF"], "BLOCK_P": tk.BLOCK_PLAYERS, "BLOCK_V": tk.BLOCK_VERTS}),
        ("_select_kernel", 4, {**common, "weights": s}, {"KP": SIZES["KP"], "BLOCK_P": tk.BLOCK_PLAYERS,
                                                         "BLOCK_M": tk.BLOCK_KEYS}),
        ("_unpack_kernel", 4, {**common, "textures": s}, {"B": SIZES["B"], "BLOCK_T": tk.BLOCK_TEXELS, "BLEND": True}),
    ]


def _ptxas_report(ptx: str, arch: int) -> dict:
    """Registers, spills and stack of one kernel's PTX, by the first bundled ptxas that
    takes its PTX version."""
    import triton

    bindir = os.path.join(os.path.dirname(triton.__file__), "backends", "nvidia", "bin")
    with tempfile.TemporaryDirectory() as tmp:
        src = os.path.join(tmp, "k.ptx")
        with open(src, "w") as f:
            f.write(ptx)
        errors = []
        for name in ("ptxas-blackwell", "ptxas"):
            exe = os.path.join(bindir, name)
            if not os.path.exists(exe):
                continue
            run = subprocess.run([exe, "-v", f"--gpu-name=sm_{arch}a", src, "-o", os.path.join(tmp, "k.cubin")],
                                 capture_output=True, text=True)
            if run.returncode == 0:
                return _parse(run.stderr) | {"ptxas": name}
            errors.append(f"{name}: {run.stderr.strip().splitlines()[-1] if run.stderr.strip() else run.returncode}")
    raise RuntimeError("no bundled ptxas assembled the kernel: " + "; ".join(errors or ["none found in " + bindir]))


def _parse(text: str) -> dict:
    out = {"registers": None, "spill_stores": 0, "spill_loads": 0, "stack": 0}
    for line in text.splitlines():
        if "Used" in line and "registers" in line:
            out["registers"] = int(line.split("Used ")[1].split(" registers")[0])
        if "spill stores" in line:
            words = line.replace(",", "").split()
            out["stack"] = int(words[words.index("stack") - 2])
            out["spill_stores"] = int(words[words.index("stores") - 3])
            out["spill_loads"] = int(words[words.index("loads") - 3])
    return out


def kernel_resources(dtype: str = "float32", arch: int = 90) -> list[dict]:
    """Each kernel compiled for sm_<arch> (Triton's backend, no GPU needed), with ptxas's
    report. Refuses to run under the interpreter (it replaces the kernels)."""
    if os.environ.get("TRITON_INTERPRET", "0") == "1":
        raise RuntimeError("benchmarks/triton_check.py compiles the kernels: run it with TRITON_INTERPRET unset")
    import triton
    from triton.backends.compiler import GPUTarget
    from triton.compiler import ASTSource

    from swishbench.kernels import triton_runtime as tk

    rows = []
    for name, warps, types, consts in launch_specs(dtype):
        fn = getattr(tk, name)
        signature = {a: ("constexpr" if a in consts else types.get(a, "*fp32")) for a in fn.arg_names}
        kernel = triton.compile(ASTSource(fn=fn, signature=signature, constexprs=consts),
                                target=GPUTarget("cuda", arch, 32), options={"num_warps": warps})
        rows.append({"kernel": name.strip("_"), "dtype": dtype, "arch": f"sm_{arch}", "warps": warps,
                     **_ptxas_report(kernel.asm["ptx"], arch)})
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arch", type=int, default=90, help="compute capability x 10 (90: H100/H200)")
    ap.add_argument("--dtype", default="float32", choices=sorted(STORAGE))
    ap.add_argument("--json", action="store_true", help="print the rows as JSON")
    args = ap.parse_args(argv)
    rows = kernel_resources(args.dtype, args.arch)
    if args.json:
        json.dump(rows, sys.stdout)
        return
    for r in rows:
        print(f"{r['kernel']:16s} {r['arch']} {r['dtype']:8s} warps {r['warps']}: {r['registers']} registers, "
              f"spills {r['spill_stores']} / {r['spill_loads']} bytes (stores / loads), stack {r['stack']} bytes")


if __name__ == "__main__":
    main()
