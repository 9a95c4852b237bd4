"""Compiled (numba) DD2 time update of SOFastSLAM (the paper's eqs. 9, 10, 13, 14, 17-19).

Used per particle (``options["time_update"] = "per-particle"``) and on the canonical particle of
the equivariant update (docs/equivariant.md); ``estimators.sofastslam`` holds the numpy reference.
"""

from __future__ import annotations

import math

from numba import njit

from . import kernels as kn

__all__ = ["predict_kernel"]


@njit(cache=True, nogil=True)
def predict_kernel(poses, sx, code, prm, u, sw, dt, h, a):
    """DD2 time update of every particle's pose and pose square root, in place (eqs. 9-19).

    ``u`` (3,) control (zero-padded), ``sw`` (nw,) control noise std (diagonal S_w),
    ``a`` (3, 2 (3 + nw)) scratch. Column layout ``[S_xx1, S_xw1, S_xx2, S_xw2]``.
    """
    m = poses.shape[0]
    nw = sw.shape[0]
    c2 = math.sqrt(h * h - 1.0) / (2.0 * h * h)
    i2h = 1.0 / (2.0 * h)
    i2h2 = 1.0 / (2.0 * h * h)
    u0 = u[0]
    u1 = u[1]
    u2 = u[2]
    o2 = 3 + nw  # offset of the second-order block
    if code == 0:
        # bicycle: shared (hoisted) values of the control and its perturbations
        vdt = u0 * dt
        wb = prm[0]
        sg = math.sin(u1)
        dth0 = vdt * sg / wb
        dv = h * sw[0] * dt  # V perturbation times dt
        dg = h * sw[1]
        cdg = math.cos(dg)
        sdg = math.sin(dg)
        dthp = vdt * math.sin(u1 + dg) / wb - dth0
        dthm = vdt * math.sin(u1 - dg) / wb - dth0
        for i in range(m):
            px = poses[i, 0]
            py = poses[i, 1]
            pt = poses[i, 2]
            ang = u1 + pt
            C = math.cos(ang)
            S = math.sin(ang)
            sumx = 0.0
            sumy = 0.0
            sumt = 0.0
            for c in range(3):
                ax = h * sx[i, 0, c]
                ay = h * sx[i, 1, c]
                at = h * sx[i, 2, c]
                if at != 0.0:
                    cd = math.cos(at)
                    sd = math.sin(at)
                else:
                    cd = 1.0
                    sd = 0.0
                cp = C * cd - S * sd
                sp = S * cd + C * sd
                cm = C * cd + S * sd
                sm = S * cd - C * sd
                dpx = ax + vdt * (cp - C)
                dpy = ay + vdt * (sp - S)
                dpt = kn.wrap(at)
                dmx = -ax + vdt * (cm - C)
                dmy = -ay + vdt * (sm - S)
                dmt = kn.wrap(-at)
                a[0, c] = (dpx - dmx) * i2h
                a[1, c] = (dpy - dmy) * i2h
                a[2, c] = (dpt - dmt) * i2h
                a[0, o2 + c] = c2 * (dpx + dmx)
                a[1, o2 + c] = c2 * (dpy + dmy)
                a[2, o2 + c] = c2 * (dpt + dmt)
                sumx += dpx + dmx
                sumy += dpy + dmy
                sumt += dpt + dmt
            # speed: f is linear in V -> first order only
            a[0, 3] = dv * C / h
            a[1, 3] = dv * S / h
            a[2, 3] = dv * sg / wb / h
            a[0, o2 + 3] = 0.0
            a[1, o2 + 3] = 0.0
            a[2, o2 + 3] = 0.0
            # steer
            cp = C * cdg - S * sdg
            sp = S * cdg + C * sdg
            cm = C * cdg + S * sdg
            sm = S * cdg - C * sdg
            dpx = vdt * (cp - C)
            dpy = vdt * (sp - S)
            dmx = vdt * (cm - C)
            dmy = vdt * (sm - S)
            a[0, 4] = (dpx - dmx) * i2h
            a[1, 4] = (dpy - dmy) * i2h
            a[2, 4] = (dthp - dthm) * i2h
            a[0, o2 + 4] = c2 * (dpx + dmx)
            a[1, o2 + 4] = c2 * (dpy + dmy)
            a[2, o2 + 4] = c2 * (dthp + dthm)
            sumx += dpx + dmx
            sumy += dpy + dmy
            sumt += dthp + dthm
            poses[i, 0] = px + vdt * C + sumx * i2h2
            poses[i, 1] = py + vdt * S + sumy * i2h2
            poses[i, 2] = kn.wrap(pt + dth0 + sumt * i2h2)
            kn.tria_inplace(a, 3)
            for r in range(3):
                for c in range(3):
                    sx[i, r, c] = a[r, c]
        return
    # generic model: evaluate the motion function at every DD2 point
    for i in range(m):
        px = poses[i, 0]
        py = poses[i, 1]
        pt = poses[i, 2]
        f0x, f0y, f0t = kn.motion(code, prm, px, py, pt, u0, u1, u2, dt)
        sumx = 0.0
        sumy = 0.0
        sumt = 0.0
        for c in range(3 + nw):
            if c < 3:
                ax = h * sx[i, 0, c]
                ay = h * sx[i, 1, c]
                at = h * sx[i, 2, c]
                fpx, fpy, fpt = kn.motion(code, prm, px + ax, py + ay, pt + at, u0, u1, u2, dt)
                fmx, fmy, fmt = kn.motion(code, prm, px - ax, py - ay, pt - at, u0, u1, u2, dt)
                col1 = c
                col2 = o2 + c
            else:
                q = c - 3
                d = h * sw[q]
                e0 = d if q == 0 else 0.0
                e1 = d if q == 1 else 0.0
                e2 = d if q == 2 else 0.0
                fpx, fpy, fpt = kn.motion(code, prm, px, py, pt, u0 + e0, u1 + e1, u2 + e2, dt)
                fmx, fmy, fmt = kn.motion(code, prm, px, py, pt, u0 - e0, u1 - e1, u2 - e2, dt)
                col1 = c
                col2 = o2 + c
            dpx = fpx - f0x
            dpy = fpy - f0y
            dpt = kn.wrap(fpt - f0t)
            dmx = fmx - f0x
            dmy = fmy - f0y
            dmt = kn.wrap(fmt - f0t)
            a[0, col1] = (dpx - dmx) * i2h
            a[1, col1] = (dpy - dmy) * i2h
            a[2, col1] = (dpt - dmt) * i2h
            a[0, col2] = c2 * (dpx + dmx)
            a[1, col2] = c2 * (dpy + dmy)
            a[2, col2] = c2 * (dpt + dmt)
            sumx += dpx + dmx
            sumy += dpy + dmy
            sumt += dpt + dmt
        poses[i, 0] = f0x + sumx * i2h2
        poses[i, 1] = f0y + sumy * i2h2
        poses[i, 2] = kn.wrap(f0t + sumt * i2h2)
        kn.tria_inplace(a, 3)
        for r in range(3):
            for c in range(3):
                sx[i, r, c] = a[r, c]
