"""Runs CoACD in a child process: ``python -m adadex_drake.objects.coacd_child IN.npz OUT.npz [MAX_BYTES]``.

CoACD is native code that can crash on meshes it does not expect (measured: a segfault on pybullet's
``teddy2_VHACD_CHs.obj``, a union of overlapping hulls), and a crash in the caller's process would take a
whole evaluation or collection down with it. `drake_export.convex_decomposition` therefore runs it here.
IN.npz holds ``vertices`` (V, 3), ``faces`` (F, 3) and the settings as scalars; OUT.npz gets the
vertices of every piece CoACD returns as ``piece_<i>`` (the caller takes each piece's hull). MAX_BYTES caps
the child's address space (``RLIMIT_AS``) before CoACD is imported: an allocation past it fails and the child
exits with an error instead of taking the machine's memory.
"""

import resource
import sys

import numpy as np


def main(argv: list[str]) -> int:
    source, target, *limit = argv
    if limit:
        resource.setrlimit(resource.RLIMIT_AS, (int(limit[0]), int(limit[0])))
    import coacd

    data = np.load(source)
    settings = {k: data[k].item() for k in data.files if k not in ("vertices", "faces")}
    coacd.set_log_level("error")
    parts = coacd.run_coacd(coacd.Mesh(data["vertices"].astype(np.float64), data["faces"].astype(np.int32)),
                            **settings)
    np.savez(target, **{f"piece_{i}": np.asarray(vertices, dtype=np.float64) for i, (vertices, _) in enumerate(parts)})
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
