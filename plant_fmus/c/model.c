/*
 * WMRPlant -- the physics.  Same equations and integration scheme as
 * plant_fmus/reference.py (ReferencePlant), written operation for operation
 * in the same order so that both give the same doubles.
 *
 *   omega_R,L = (v +- R omega) / r                        wheel speeds
 *   L_a di/dt = u - r_a i - k_b n_g omega_wheel            (L_a = 0: algebraic)
 *   tau_R,L   = n_g k_tau i_R,L                            wheel torques
 *   m v'      = (tau_R + tau_L)/r - b_v v - f_v sign v - d_v sin t
 *   J omega'  = R (tau_R - tau_L)/r - b_w omega - f_w sign omega - d_w cos t
 *   x' = v cos theta,  y' = v sin theta,  theta' = omega
 *
 * Integration: a communication step dt is cut into n = ceil(dt/h_max - 1e-9)
 * equal substeps, each one classical RK4 step of (x, y, theta, v, omega).
 * With L_a > 0, i = i_qs(u, v, omega) + e, where e' = -e/tau_e - di_qs/dt
 * (tau_e = L_a/r_a) is integrated exactly with di_qs/dt frozen at the
 * substep start; the RK4 stages see e through its exact mean over the
 * substep, the state update uses e(h).  Stable for any step, and -> the
 * L_a = 0 scheme as L_a -> 0 (error proportional to L_a).
 */
#include <math.h>
#include <stdio.h>
#include <string.h>

#include "model.h"

typedef enum { K_INDEPENDENT, K_INPUT, K_OUTPUT, K_FIXED, K_TUNABLE } Kind;
typedef enum { R_NONE, R_FINITE, R_POSITIVE, R_NONNEGATIVE } Range;

typedef struct {
    const char *name;
    Kind kind;
    Range range;
    ptrdiff_t offset; /* into ModelData, -1 if computed */
} VariableInfo;

#define FIELD(f) ((ptrdiff_t)offsetof(ModelData, f))

static const VariableInfo VARIABLES[NUMBER_OF_VARIABLES] = {
    [vr_time]    = {"time",    K_INDEPENDENT, R_NONE,        -1},
    [vr_u_R]     = {"u_R",     K_INPUT,       R_FINITE,      FIELD(u_R)},
    [vr_u_L]     = {"u_L",     K_INPUT,       R_FINITE,      FIELD(u_L)},
    [vr_x]       = {"x",       K_OUTPUT,      R_NONE,        FIELD(x)},
    [vr_y]       = {"y",       K_OUTPUT,      R_NONE,        FIELD(y)},
    [vr_theta]   = {"theta",   K_OUTPUT,      R_NONE,        FIELD(theta)},
    [vr_v]       = {"v",       K_OUTPUT,      R_NONE,        FIELD(v)},
    [vr_omega]   = {"omega",   K_OUTPUT,      R_NONE,        FIELD(omega)},
    [vr_omega_R] = {"omega_R", K_OUTPUT,      R_NONE,        -1},
    [vr_omega_L] = {"omega_L", K_OUTPUT,      R_NONE,        -1},
    [vr_i_R]     = {"i_R",     K_OUTPUT,      R_NONE,        -1},
    [vr_i_L]     = {"i_L",     K_OUTPUT,      R_NONE,        -1},
    [vr_m]       = {"m",       K_FIXED,       R_POSITIVE,    FIELD(m)},
    [vr_J]       = {"J",       K_FIXED,       R_POSITIVE,    FIELD(J)},
    [vr_R]       = {"R",       K_FIXED,       R_POSITIVE,    FIELD(R)},
    [vr_r]       = {"r",       K_FIXED,       R_POSITIVE,    FIELD(r)},
    [vr_r_a]     = {"r_a",     K_FIXED,       R_POSITIVE,    FIELD(r_a)},
    [vr_L_a]     = {"L_a",     K_FIXED,       R_NONNEGATIVE, FIELD(L_a)},
    [vr_k_b]     = {"k_b",     K_FIXED,       R_NONNEGATIVE, FIELD(k_b)},
    [vr_k_tau]   = {"k_tau",   K_FIXED,       R_POSITIVE,    FIELD(k_tau)},
    [vr_n_g]     = {"n_g",     K_FIXED,       R_POSITIVE,    FIELD(n_g)},
    [vr_b_v]     = {"b_v",     K_TUNABLE,     R_NONNEGATIVE, FIELD(b_v)},
    [vr_b_w]     = {"b_w",     K_TUNABLE,     R_NONNEGATIVE, FIELD(b_w)},
    [vr_f_v]     = {"f_v",     K_TUNABLE,     R_NONNEGATIVE, FIELD(f_v)},
    [vr_f_w]     = {"f_w",     K_TUNABLE,     R_NONNEGATIVE, FIELD(f_w)},
    [vr_d_v]     = {"d_v",     K_TUNABLE,     R_FINITE,      FIELD(d_v)},
    [vr_d_w]     = {"d_w",     K_TUNABLE,     R_FINITE,      FIELD(d_w)},
    [vr_u_max]   = {"u_max",   K_TUNABLE,     R_NONNEGATIVE, FIELD(u_max)},
    [vr_h_max]   = {"h_max",   K_FIXED,       R_POSITIVE,    FIELD(h_max)},
    [vr_x0]      = {"x0",      K_FIXED,       R_FINITE,      FIELD(x0)},
    [vr_y0]      = {"y0",      K_FIXED,       R_FINITE,      FIELD(y0)},
    [vr_theta0]  = {"theta0",  K_FIXED,       R_FINITE,      FIELD(theta0)},
    [vr_v0]      = {"v0",      K_FIXED,       R_FINITE,      FIELD(v0)},
    [vr_omega0]  = {"omega0",  K_FIXED,       R_FINITE,      FIELD(omega0)},
};

#define DOUBLE_AT(d, off) (*(double *)((char *)(d) + (off)))
#define CDOUBLE_AT(d, off) (*(const double *)((const char *)(d) + (off)))

void setStartValues(ModelData *d) {
    memset(d, 0, sizeof(*d));
    d->u_R = 0.0;
    d->u_L = 0.0;
    d->m = 9.0;
    d->J = 5.0;
    d->R = 0.2;
    d->r = 0.05;
    d->r_a = 1.6;
    d->L_a = 0.0;
    d->k_b = 0.019;
    d->k_tau = 0.2639;
    d->n_g = 10.0;
    /* paper's F = [30 v + 4 sign v, ...] times k_u1 = n_g k_tau / r_a = 1.649375 */
    d->b_v = 49.48125;
    d->b_w = 49.48125;
    d->f_v = 6.5975;
    d->f_w = 6.5975;
    d->d_v = 0.1;
    d->d_w = 0.1;
    d->u_max = 0.0;
    d->h_max = 1e-3;
    d->x0 = 0.0;
    d->y0 = 0.0;
    d->theta0 = 0.0;
    d->v0 = 0.0;
    d->omega0 = 0.0;
    calculateValues(d);
}

/* ---- algebra (mirrors ReferencePlant) ------------------------------------ */

static double sign_of(double a) {
    return a > 0.0 ? 1.0 : (a < 0.0 ? -1.0 : 0.0);
}

static void clipped_inputs(const ModelData *d, double *uR, double *uL) {
    double a = d->u_R, b = d->u_L;
    if (d->u_max > 0) {
        const double lim = d->u_max;
        a = fmin(fmax(a, -lim), lim);
        b = fmin(fmax(b, -lim), lim);
    }
    *uR = a;
    *uL = b;
}

static void quasi_static_currents(const ModelData *d, double uR, double uL,
                                  double v, double w, double *qR, double *qL) {
    const double wR = (v + d->R * w) / d->r;
    const double wL = (v - d->R * w) / d->r;
    const double g = d->k_b * d->n_g;
    *qR = (uR - g * wR) / d->r_a;
    *qL = (uL - g * wL) / d->r_a;
}

/* accelerations given the (sin t, cos t) of the disturbance */
static void accelerations(const ModelData *d, double sin_t, double cos_t, double v,
                          double w, double iR, double iL, double *vd, double *wd) {
    const double tR = d->n_g * d->k_tau * iR;
    const double tL = d->n_g * d->k_tau * iL;
    *vd = ((tR + tL) / d->r - d->b_v * v - d->f_v * sign_of(v) - d->d_v * sin_t) / d->m;
    *wd = (d->R * (tR - tL) / d->r - d->b_w * w - d->f_w * sign_of(w) - d->d_w * cos_t) / d->J;
}

void calculateValues(ModelData *d) {
    d->x = d->x0;
    d->y = d->y0;
    d->theta = d->theta0;
    d->v = d->v0;
    d->omega = d->omega0;
    /* initial currents: quasi-static for zero voltage (ReferencePlant.create) */
    quasi_static_currents(d, 0.0, 0.0, d->v, d->omega, &d->i_R, &d->i_L);
}

/* ---- checks -------------------------------------------------------------- */

static Status checkRange(unsigned int vr, double value, char *msg, size_t len) {
    const VariableInfo *vi = &VARIABLES[vr];
    const char *what = vi->kind == K_INPUT ? "input" : "parameter";
    if (!isfinite(value)) {
        snprintf(msg, len, "%s %s must be finite, got %g", what, vi->name, value);
        return Error;
    }
    if (vi->range == R_POSITIVE && !(value > 0)) {
        snprintf(msg, len, "%s %s must be > 0, got %.17g", what, vi->name, value);
        return Error;
    }
    if (vi->range == R_NONNEGATIVE && !(value >= 0)) {
        snprintf(msg, len, "%s %s must be >= 0, got %.17g", what, vi->name, value);
        return Error;
    }
    return OK;
}

Status validateModelData(const ModelData *d, char *msg, size_t len) {
    unsigned int vr;
    for (vr = 0; vr < NUMBER_OF_VARIABLES; vr++) {
        const VariableInfo *vi = &VARIABLES[vr];
        if (vi->offset < 0) continue;
        if (vi->kind == K_OUTPUT) {
            if (!isfinite(CDOUBLE_AT(d, vi->offset))) {
                snprintf(msg, len, "state %s is not finite", vi->name);
                return Error;
            }
        } else if (checkRange(vr, CDOUBLE_AT(d, vi->offset), msg, len) != OK) {
            return Error;
        }
    }
    if (!isfinite(d->i_R) || !isfinite(d->i_L)) {
        snprintf(msg, len, "state i_R/i_L is not finite");
        return Error;
    }
    return OK;
}

Status checkReal(ModelState state, unsigned int vr, double value, char *msg, size_t len) {
    if (vr >= NUMBER_OF_VARIABLES) {
        snprintf(msg, len, "unknown value reference %u", vr);
        return Error;
    }
    const VariableInfo *vi = &VARIABLES[vr];
    switch (vi->kind) {
    case K_INDEPENDENT:
    case K_OUTPUT:
        snprintf(msg, len, "variable %s (vr %u) cannot be set", vi->name, vr);
        return Error;
    case K_FIXED:
        if (!(state & (Instantiated | InitializationMode))) {
            snprintf(msg, len, "parameter %s has variability fixed and can only be set "
                     "before fmi2ExitInitializationMode", vi->name);
            return Error;
        }
        break;
    case K_TUNABLE:
    case K_INPUT:
        break;
    }
    return checkRange(vr, value, msg, len);
}

void setReal(ModelState state, ModelData *d, unsigned int vr, double value) {
    DOUBLE_AT(d, VARIABLES[vr].offset) = value;
    if (state & (Instantiated | InitializationMode)) calculateValues(d);
}

Status getReal(const ModelData *d, double time, unsigned int vr, double *value,
               char *msg, size_t len) {
    double val, uR, uL, qR, qL;
    switch (vr) {
    case vr_time:    val = time; break;
    case vr_omega_R: val = (d->v + d->R * d->omega) / d->r; break;
    case vr_omega_L: val = (d->v - d->R * d->omega) / d->r; break;
    case vr_i_R:
    case vr_i_L:
        if (d->L_a > 0) {
            val = vr == vr_i_R ? d->i_R : d->i_L;
        } else {
            clipped_inputs(d, &uR, &uL);
            quasi_static_currents(d, uR, uL, d->v, d->omega, &qR, &qL);
            val = vr == vr_i_R ? qR : qL;
        }
        break;
    default:
        if (vr >= NUMBER_OF_VARIABLES || VARIABLES[vr].offset < 0) {
            snprintf(msg, len, "unknown value reference %u", vr);
            return Error;
        }
        val = CDOUBLE_AT(d, VARIABLES[vr].offset);
    }
    if (!isfinite(val)) {
        snprintf(msg, len, "%s evaluates to a non-finite value (%g); inputs or "
                 "parameters out of any sensible range", VARIABLES[vr].name, val);
        return Error;
    }
    *value = val;
    return OK;
}

/* ---- integration --------------------------------------------------------- */

typedef struct {
    double uR, uL;          /* clipped inputs, held over the step */
    int inductive;          /* L_a > 0 */
    double tau_e;
    double ebR, ebL;        /* mean of e over the substep (seen by the RK4 stages) */
    double ehR, ehL;        /* e at the substep end */
} SubstepCtx;

/* derivative of (x, y, theta, v, omega) at stage state (th, v, w); s_t, c_t =
 * sin, cos of the stage time */
static void deriv(const ModelData *d, const SubstepCtx *c, double s_t, double c_t,
                  double th, double v, double w, double k[5]) {
    double qR, qL, vd, wd;
    quasi_static_currents(d, c->uR, c->uL, v, w, &qR, &qL);
    accelerations(d, s_t, c_t, v, w, qR + c->ebR, qL + c->ebL, &vd, &wd);
    k[0] = v * cos(th);
    k[1] = v * sin(th);
    k[2] = w;
    k[3] = vd;
    k[4] = wd;
}

static void substep(ModelData *d, SubstepCtx *c, double t, double h) {
    double k1[5], k2[5], k3[5], k4[5];
    double qR, qL;

    if (c->inductive) {
        double vd, wd;
        quasi_static_currents(d, c->uR, c->uL, d->v, d->omega, &qR, &qL);
        const double e0R = d->i_R - qR;
        const double e0L = d->i_L - qL;
        /* d i_qs / dt at the substep start, from the accelerations with the actual current */
        accelerations(d, sin(t), cos(t), d->v, d->omega, d->i_R, d->i_L, &vd, &wd);
        const double g = d->k_b * d->n_g / d->r_a;
        const double dqR = -g * (vd + d->R * wd) / d->r;
        const double dqL = -g * (vd - d->R * wd) / d->r;
        const double essR = -c->tau_e * dqR;
        const double essL = -c->tau_e * dqL;
        /* e(s) = ess + (e0 - ess) exp(-s / tau_e): its mean over [0, h] and its end value */
        const double mean = -expm1(-h / c->tau_e) * c->tau_e / h;
        const double decay = exp(-h / c->tau_e);
        c->ebR = essR + (e0R - essR) * mean;
        c->ebL = essL + (e0L - essL) * mean;
        c->ehR = essR + (e0R - essR) * decay;
        c->ehL = essL + (e0L - essL) * decay;
    }

    const double t_mid = t + h / 2;
    const double t_end = t + h;
    const double s0 = sin(t), c0 = cos(t);
    const double sm = sin(t_mid), cm = cos(t_mid);
    const double s1 = sin(t_end), c1 = cos(t_end);
    const double th = d->theta, v = d->v, w = d->omega;

    deriv(d, c, s0, c0, th, v, w, k1);
    deriv(d, c, sm, cm, th + h / 2 * k1[2], v + h / 2 * k1[3], w + h / 2 * k1[4], k2);
    deriv(d, c, sm, cm, th + h / 2 * k2[2], v + h / 2 * k2[3], w + h / 2 * k2[4], k3);
    deriv(d, c, s1, c1, th + h * k3[2], v + h * k3[3], w + h * k3[4], k4);

    d->x += h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0]);
    d->y += h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1]);
    d->theta += h / 6 * (k1[2] + 2 * k2[2] + 2 * k3[2] + k4[2]);
    d->v += h / 6 * (k1[3] + 2 * k2[3] + 2 * k3[3] + k4[3]);
    d->omega += h / 6 * (k1[4] + 2 * k2[4] + 2 * k3[4] + k4[4]);

    if (c->inductive) {
        quasi_static_currents(d, c->uR, c->uL, d->v, d->omega, &qR, &qL);
        d->i_R = qR + c->ehR;
        d->i_L = qL + c->ehL;
    }
}

Status doStep(ModelData *d, double t, double h, char *msg, size_t len) {
    if (!(h > 0) || !isfinite(h)) {
        snprintf(msg, len, "communicationStepSize must be finite and > 0, got %g", h);
        return Error;
    }
    const double q = ceil(h / d->h_max - 1e-9);
    if (!(q <= WMR_MAX_SUBSTEPS)) {
        snprintf(msg, len, "communicationStepSize %g with h_max %g needs %g substeps "
                 "(limit %g)", h, d->h_max, q, WMR_MAX_SUBSTEPS);
        return Error;
    }
    const long n = q < 1 ? 1 : (long)q;
    const double hs = h / (double)n;

    ModelData before = *d;
    SubstepCtx c;
    memset(&c, 0, sizeof(c));
    clipped_inputs(d, &c.uR, &c.uL);
    c.inductive = d->L_a > 0;
    c.tau_e = c.inductive ? d->L_a / d->r_a : 0.0;

    long k;
    for (k = 0; k < n; k++) {
        substep(d, &c, t + (double)k * hs, hs);
    }

    /* never hand out a non-finite state: reject the step instead */
    const double outs[] = {d->x, d->y, d->theta, d->v, d->omega, d->i_R, d->i_L,
                           (d->v + d->R * d->omega) / d->r, (d->v - d->R * d->omega) / d->r};
    size_t j;
    int finite = 1;
    for (j = 0; j < sizeof(outs) / sizeof(outs[0]); j++) finite &= isfinite(outs[j]) != 0;
    if (!finite) {
        *d = before;
        snprintf(msg, len, "the state became non-finite during the step from t=%.17g "
                 "(u_R=%g, u_L=%g); step rejected, state kept at t=%.17g",
                 t, before.u_R, before.u_L, t);
        return Error;
    }
    return OK;
}
