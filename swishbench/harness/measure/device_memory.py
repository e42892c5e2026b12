"""Device memory of one backend column, as its own delta.

A snapshot reads what the frameworks already loaded in this process report (torch's
caching allocator, warp's memory pool) and the device's free memory (``cudaMemGetInfo``,
which also sees cuBLAS workspaces, graph pools and anything a framework allocates outside
its allocator). The harness takes one before a column is built and one after it has been
warmed up and calibrated; the difference is that column's memory, and the rate probes
(run before any column) are never in it. A snapshot never initialises CUDA in a framework
that has not done so already, so a CPU-only run costs nothing here.
"""

from __future__ import annotations

import sys


def _torch_cuda():
    torch = sys.modules.get("torch")
    if torch is None or not torch.cuda.is_available() or not torch.cuda.is_initialized():
        return None
    return torch


def _warp_cuda():
    wp = sys.modules.get("warp")
    if wp is None:
        return None
    try:
        return wp if wp.get_cuda_device_count() > 0 else None
    except Exception:  # no driver
        return None


def snapshot() -> dict:
    """Bytes in use now, per source (absent sources are left out); resets torch's peak.

    Garbage (runtimes of an earlier sweep point) is collected and torch's unused cached
    blocks are released first, so that what is counted is what is alive."""
    import gc

    out: dict[str, int] = {}
    torch, wp = _torch_cuda(), _warp_cuda()
    if torch is None and wp is None:
        return out  # no device memory to count: skip the collection (~0.1 s a snapshot)
    gc.collect()
    if torch is not None:
        torch.cuda.synchronize()
        torch.cuda.empty_cache()
        free, total = torch.cuda.mem_get_info()
        out.update(device_used=int(total - free), torch_allocated=int(torch.cuda.memory_allocated()),
                   torch_reserved=int(torch.cuda.memory_reserved()),
                   torch_peak=int(torch.cuda.max_memory_allocated()))
        torch.cuda.reset_peak_memory_stats()
    if wp is not None:
        wp.synchronize()
        device = wp.get_device("cuda:0")
        current = getattr(wp, "get_mempool_used_mem_current", None)
        if current is not None:
            out["warp_mempool"] = int(current(device))
        free, total = getattr(device, "free_memory", None), getattr(device, "total_memory", None)
        if "device_used" not in out and isinstance(free, int) and isinstance(total, int):
            out["device_used"] = int(total - free)
    return out


def delta(before: dict, after: dict) -> dict:
    """What a column added between two snapshots (bytes): ``allocated`` (live allocations in
    the frameworks' allocators: torch's tensors plus warp's memory pool, the figure to read),
    ``torch_allocated`` / ``torch_reserved`` / ``warp_mempool`` apart, ``torch_peak`` (the
    highest live tensors while it was built and run, above its start: torch.compile's
    temporaries show here) and ``device_used`` (cudaMemGetInfo: also what the frameworks
    allocate outside their pools, but 0 where an allocation was served from memory a pool
    had reserved already, so it is a lower bound per column)."""
    out = {}
    for key in ("device_used", "torch_allocated", "torch_reserved", "warp_mempool"):
        if key in before and key in after:
            out[key] = int(after[key] - before[key])
    if "torch_peak" in after and "torch_allocated" in before:
        out["torch_peak"] = int(max(0, after["torch_peak"] - before["torch_allocated"]))
    if "torch_allocated" in out or "warp_mempool" in out:
        out["allocated"] = out.get("torch_allocated", 0) + out.get("warp_mempool", 0)
    return out
