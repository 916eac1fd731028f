"""Runs a measurement sequence through filterpy's ExtendedKalmanFilter (the peer).

The model is written here again from filters/EQUATIONS.md (eqs. 2-7, 2c, 15, 15b),
independently of the Rust code: constant-velocity prediction with white-noise acceleration,
heading and scale random walks, the fix offset's Gauss-Markov decay over the distance flown,
stochastic cloning of (p_n, p_e, yaw) for odometry, and the odometry and position measurement
functions with their Jacobians. filterpy does the predict and the Joseph-form update.

Input (argv[1]): a text file of lines
    config ACCEL_NOISE YAW_NOISE SCALE_NOISE FIX_BIAS_STD FIX_BIAS_LENGTH
    init T X0..X10 P00..P10,10
    odo T0 T1 DX DY DTHETA R00..R22
    pos T N E R00..R11 LOADING (0: no shared offset; else the offset's loading a, eq. 15b)
Output (stdout): the final 11 state values and 121 covariance values, one per line.
"""
import sys

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

PN, PE, VN, VE, YAW, S, CN, CE, CYAW, BN, BE = range(11)
NX = 11


def wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def main(path):
    lines = [l.split() for l in open(path) if l.strip()]
    qa = qy = qs = None
    bias = (0.0, 1.0)
    ekf = ExtendedKalmanFilter(dim_x=NX, dim_z=3)
    t = None
    clone_t = None
    for parts in lines:
        kind, vals = parts[0], [float(v) for v in parts[1:]]
        if kind == "config":
            qa, qy, qs = vals[0] ** 2, vals[1] ** 2, vals[2] ** 2
            bias = (vals[3], vals[4])
        elif kind == "init":
            t = vals[0]
            ekf.x = np.array(vals[1 : 1 + NX]).reshape(NX, 1)
            ekf.P = np.array(vals[1 + NX : 1 + NX + NX * NX]).reshape(NX, NX)
        elif kind == "odo":
            t0, t1, dx, dy, dth = vals[:5]
            r = np.array(vals[5:14]).reshape(3, 3)
            if clone_t != t0:
                t = predict(ekf, t, t0, qa, qy, qs, bias)
                clone(ekf)
            t = predict(ekf, t, t1, qa, qy, qs, bias)
            z = np.array([[dx], [dy], [dth]])
            ekf.update(z, odo_jacobian, odo_h, R=r, residual=odo_residual)
            ekf.x[YAW, 0] = wrap(ekf.x[YAW, 0])
            ekf.x[CYAW, 0] = wrap(ekf.x[CYAW, 0])
            clone(ekf)
            clone_t = t1
        elif kind == "pos":
            tf, n, e = vals[:3]
            r = np.array(vals[3:7]).reshape(2, 2)
            t = predict(ekf, t, tf, qa, qy, qs, bias)
            h = np.zeros((2, NX))
            h[0, PN] = 1.0
            h[1, PE] = 1.0
            if vals[7] != 0.0 and bias[0] > 0.0:
                h[0, BN] = vals[7]
                h[1, BE] = vals[7]
            ekf.update(np.array([[n], [e]]), lambda x: h, lambda x: h @ x, R=r)
            ekf.x[YAW, 0] = wrap(ekf.x[YAW, 0])
            ekf.x[CYAW, 0] = wrap(ekf.x[CYAW, 0])
        else:
            raise SystemExit(f"{path}: unknown line kind {kind!r}")
    for v in ekf.x.ravel():
        print(repr(float(v)))
    for v in ekf.P.ravel():
        print(repr(float(v)))


def predict(ekf, t, t_new, qa, qy, qs, bias):
    dt = t_new - t
    if dt <= 0:
        return t
    f = np.eye(NX)
    f[PN, VN] = dt
    f[PE, VE] = dt
    q = np.zeros((NX, NX))
    sb, length = bias
    if sb > 0.0:
        x = ekf.x.ravel()
        phi = np.exp(-np.hypot(x[VN], x[VE]) * dt / length)
        for b in (BN, BE):
            f[b, b] = phi
            q[b, b] = sb**2 * (1.0 - phi**2)
    for p, v in ((PN, VN), (PE, VE)):
        q[p, p] = qa * dt**3 / 3
        q[p, v] = q[v, p] = qa * dt**2 / 2
        q[v, v] = qa * dt
    q[YAW, YAW] = qy * dt
    q[S, S] = qs * dt
    ekf.F = f
    ekf.Q = q
    ekf.predict()
    return t_new


def clone(ekf):
    j = np.eye(NX)
    for c, o in ((CN, PN), (CE, PE), (CYAW, YAW)):
        j[c, :] = 0.0
        j[c, o] = 1.0
    ekf.x = j @ ekf.x
    ekf.P = j @ ekf.P @ j.T


def odo_h(x):
    x = x.ravel()
    s, c = np.sin(x[CYAW]), np.cos(x[CYAW])
    dn, de = x[PN] - x[CN], x[PE] - x[CE]
    return np.array([[x[S] * (c * dn + s * de)], [x[S] * (-s * dn + c * de)], [wrap(x[YAW] - x[CYAW])]])


def odo_jacobian(x):
    x = x.ravel()
    s, c = np.sin(x[CYAW]), np.cos(x[CYAW])
    dn, de = x[PN] - x[CN], x[PE] - x[CE]
    k = x[S]
    h = np.zeros((3, NX))
    h[0, [PN, PE, CN, CE]] = [k * c, k * s, -k * c, -k * s]
    h[0, S] = c * dn + s * de
    h[0, CYAW] = k * (-s * dn + c * de)
    h[1, [PN, PE, CN, CE]] = [-k * s, k * c, k * s, -k * c]
    h[1, S] = -s * dn + c * de
    h[1, CYAW] = k * (-c * dn - s * de)
    h[2, YAW] = 1.0
    h[2, CYAW] = -1.0
    return h


def odo_residual(a, b):
    r = a - b
    r[2, 0] = wrap(r[2, 0])
    return r


if __name__ == "__main__":
    main(sys.argv[1])
