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
 * Coulomb friction at v = 0 (stick-slip; the same for omega with M, f_w):
 * with F = (tau_R + tau_L)/r - d_v sin t the force on the robot at v = 0,
 * |F| <= f_v: it sticks (v' = 0, static friction -F); F > f_v: it slides
 * forward (friction -f_v), F < -f_v: backward (+f_v).
 *
 * Integration: a communication step dt is cut into n = ceil(dt/h_max - 1e-9)
 * equal substeps, each one classical RK4 step of (x, y, theta, v, omega) in
 * the friction modes of its start (smooth right-hand side).  Where v or omega
 * reaches 0, or a stuck speed's |F| exceeds f, inside a substep, the substep
 * is cut at that instant (Illinois root finding on the RK4 step map), the
 * speed set to exactly 0, and the rest integrated in the new mode: the
 * scheme stays fourth order through reversals.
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

/* WMR_GLIBC_COMPAT (Linux x86-64, linked with -lm): glibc 2.29 gave exp a new symbol version, the
 * same function without the old SVID error hooks.  Binding the first version keeps the binary
 * loadable on older glibc (plant_fmus/build.py defines it and checks that no symbol newer than
 * GLIBC_2.17 is needed); the results are the same doubles.  Without it (e.g. an importer's build
 * that does not link libm) exp binds to the current version. */
#if defined(WMR_GLIBC_COMPAT) && defined(__GLIBC__) && defined(__x86_64__)
__asm__(".symver exp,exp@GLIBC_2.2.5");
#endif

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
                     "until the end of initialization mode", vi->name);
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

/* Friction modes over a segment of a substep (decided at its start, fixed inside it, so that
 * each RK4 step integrates a smooth right-hand side):
 *   slide: Coulomb force -f sv with sv = +1 or -1 (the sign of the speed, or at speed 0 the
 *          sign of the force that breaks away);
 *   stuck: the speed is 0 and stays 0; static friction takes up the force (|F| <= f).
 * With f = 0 there is no mode (sv = 0, never stuck) and no event. */
typedef struct {
    double sv, sw;          /* direction of the Coulomb force (+1, -1; 0: none) */
    int stuck_v, stuck_w;   /* the speed is held at 0 */
} Modes;

typedef struct {
    double uR, uL;          /* clipped inputs, held over the step */
    int inductive;          /* L_a > 0 */
    double tau_e;
} StepCtx;

/* a segment: start time and state, its modes, and (L_a > 0) the current deviation e at its start
 * and its quasi-steady value ess (e(s) = ess + (e0 - ess) exp(-s / tau_e)) */
typedef struct {
    double t;
    double s[5];            /* x, y, theta, v, omega */
    Modes m;
    double e0R, e0L, essR, essL;
} Segment;

/* the end of a segment of length h: state, currents, and the forces without Coulomb friction at
 * speed 0 (the quantities the stick condition |F| <= f compares) */
typedef struct {
    double s[5];
    double iR, iL;          /* armature currents (L_a > 0: i_qs + e(h)) */
    double ehR, ehL;        /* e(h) (0 when L_a = 0) */
    double Fv, Mw;
} SegmentEnd;

/* force and moment of the motors and the disturbance (no friction) at speed v = 0 / omega = 0:
 * (tau_R + tau_L)/r - d_v sin t and R (tau_R - tau_L)/r - d_w cos t.  The viscous terms are 0
 * there; the sum and the difference of the currents depend only on v and on omega. */
static void forces_at_rest(const ModelData *d, double sin_t, double cos_t, double iR, double iL,
                           double *Fv, double *Mw) {
    const double tR = d->n_g * d->k_tau * iR;
    const double tL = d->n_g * d->k_tau * iL;
    *Fv = (tR + tL) / d->r - d->d_v * sin_t;
    *Mw = d->R * (tR - tL) / d->r - d->d_w * cos_t;
}

/* accelerations given the (sin t, cos t) of the disturbance, in the friction modes m */
static void accelerations(const ModelData *d, const Modes *m, double sin_t, double cos_t,
                          double v, double w, double iR, double iL, double *vd, double *wd) {
    const double tR = d->n_g * d->k_tau * iR;
    const double tL = d->n_g * d->k_tau * iL;
    *vd = m->stuck_v ? 0.0 : ((tR + tL) / d->r - d->b_v * v - d->f_v * m->sv - d->d_v * sin_t) / d->m;
    *wd = m->stuck_w ? 0.0 : (d->R * (tR - tL) / d->r - d->b_w * w - d->f_w * m->sw - d->d_w * cos_t) / d->J;
}

/* the mode of one speed at a segment start, F the force without Coulomb friction at speed 0 */
static void decide_mode(double speed, double f, double F, double *sgn, int *stuck) {
    *stuck = 0;
    if (!(f > 0)) *sgn = 0.0;
    else if (speed > 0) *sgn = 1.0;
    else if (speed < 0) *sgn = -1.0;
    else if (F > f) *sgn = 1.0;
    else if (F < -f) *sgn = -1.0;
    else {
        *sgn = 0.0;
        *stuck = 1;
    }
}

/* start a segment at time t from the model's state: modes, and the current deviation */
static void begin_segment(const ModelData *d, const StepCtx *c, double t, Segment *g) {
    double iR, iL, qR, qL, Fv = 0.0, Mw = 0.0, s_t = 0.0, c_t = 0.0;
    /* the force at rest matters only for a speed that is exactly 0 (and has friction) */
    const int at_rest = (d->f_v > 0 && d->v == 0.0) || (d->f_w > 0 && d->omega == 0.0);
    if (at_rest || c->inductive) {
        s_t = sin(t);
        c_t = cos(t);
    }
    g->t = t;
    g->s[0] = d->x;
    g->s[1] = d->y;
    g->s[2] = d->theta;
    g->s[3] = d->v;
    g->s[4] = d->omega;
    quasi_static_currents(d, c->uR, c->uL, d->v, d->omega, &qR, &qL);
    iR = c->inductive ? d->i_R : qR;
    iL = c->inductive ? d->i_L : qL;
    if (at_rest) forces_at_rest(d, s_t, c_t, iR, iL, &Fv, &Mw);
    decide_mode(d->v, d->f_v, Fv, &g->m.sv, &g->m.stuck_v);
    decide_mode(d->omega, d->f_w, Mw, &g->m.sw, &g->m.stuck_w);
    if (c->inductive) {
        double vd, wd;
        g->e0R = d->i_R - qR;
        g->e0L = d->i_L - qL;
        /* d i_qs / dt at the segment start, from the accelerations with the actual current */
        accelerations(d, &g->m, s_t, c_t, d->v, d->omega, d->i_R, d->i_L, &vd, &wd);
        const double gg = d->k_b * d->n_g / d->r_a;
        const double dqR = -gg * (vd + d->R * wd) / d->r;
        const double dqL = -gg * (vd - d->R * wd) / d->r;
        g->essR = -c->tau_e * dqR;
        g->essL = -c->tau_e * dqL;
    }
}

/* the currents at a segment end from its state (and e(h)) */
static void end_currents(const ModelData *d, const StepCtx *c, SegmentEnd *e) {
    double qR, qL;
    quasi_static_currents(d, c->uR, c->uL, e->s[3], e->s[4], &qR, &qL);
    e->iR = c->inductive ? qR + e->ehR : qR;
    e->iL = c->inductive ? qL + e->ehL : qL;
}

/* one RK4 step of length h over the segment g (its modes held); the state and the current at its end */
static void rk4(const ModelData *d, const StepCtx *c, const Segment *g, double h, SegmentEnd *out) {
    double k1[5], k2[5], k3[5], k4[5], s[5];
    double ebR = 0.0, ebL = 0.0, ehR = 0.0, ehL = 0.0;
    double qR, qL;
    int j;
    if (c->inductive) {
        /* e(s): its mean over [0, h] (seen by the stages) and its end value */
        const double mean = -expm1(-h / c->tau_e) * c->tau_e / h;
        const double decay = exp(-h / c->tau_e);
        ebR = g->essR + (g->e0R - g->essR) * mean;
        ebL = g->essL + (g->e0L - g->essL) * mean;
        ehR = g->essR + (g->e0R - g->essR) * decay;
        ehL = g->essL + (g->e0L - g->essL) * decay;
    }
    const double t = g->t;
    const double t_mid = t + h / 2;
    const double t_end = t + h;
    const double s0 = sin(t), c0 = cos(t);
    const double sm = sin(t_mid), cm = cos(t_mid);
    const double s1 = sin(t_end), c1 = cos(t_end);
    const double th = g->s[2], v = g->s[3], w = g->s[4];

#define DERIV(S_T, C_T, TH, V, W, K) do {                                           \
        double vd_, wd_;                                                            \
        quasi_static_currents(d, c->uR, c->uL, (V), (W), &qR, &qL);                 \
        accelerations(d, &g->m, (S_T), (C_T), (V), (W), qR + ebR, qL + ebL, &vd_, &wd_); \
        (K)[0] = (V) * cos(TH);                                                     \
        (K)[1] = (V) * sin(TH);                                                     \
        (K)[2] = (W);                                                               \
        (K)[3] = vd_;                                                               \
        (K)[4] = wd_;                                                               \
    } while (0)

    DERIV(s0, c0, th, v, w, k1);
    DERIV(sm, cm, th + h / 2 * k1[2], v + h / 2 * k1[3], w + h / 2 * k1[4], k2);
    DERIV(sm, cm, th + h / 2 * k2[2], v + h / 2 * k2[3], w + h / 2 * k2[4], k3);
    DERIV(s1, c1, th + h * k3[2], v + h * k3[3], w + h * k3[4], k4);
#undef DERIV

    for (j = 0; j < 5; j++) s[j] = g->s[j] + h / 6 * (k1[j] + 2 * k2[j] + 2 * k3[j] + k4[j]);
    for (j = 0; j < 5; j++) out->s[j] = s[j];
    out->ehR = ehR;
    out->ehL = ehL;
    /* the currents and the forces at rest at the end: for the state (L_a > 0) and the stick test */
    if (c->inductive || g->m.stuck_v || g->m.stuck_w) {
        end_currents(d, c, out);
        forces_at_rest(d, s1, c1, out->iR, out->iL, &out->Fv, &out->Mw);
    }
}

/* Event function of speed j (3: v, 4: omega) at a segment end: > 0 while the mode holds.
 * Sliding: sgn * speed (the event is speed = 0, phi <= 0); stuck: f - |F| (the event is
 * breaking away, phi < 0). */
static double event_phi(const ModelData *d, const Segment *g, const SegmentEnd *e, int j) {
    if (j == 3) return g->m.stuck_v ? d->f_v - fabs(e->Fv) : g->m.sv * e->s[3];
    return g->m.stuck_w ? d->f_w - fabs(e->Mw) : g->m.sw * e->s[4];
}

static int has_events(const ModelData *d, int j) {
    return j == 3 ? d->f_v > 0 : d->f_w > 0;
}

static int event_happened(const Segment *g, int j, double phi) {
    const int stuck = j == 3 ? g->m.stuck_v : g->m.stuck_w;
    return stuck ? phi < 0 : phi <= 0;
}

/* The first time in (0, h] at which event j happens, given that it has happened at h: Illinois
 * (regula falsi that halves the value at an end kept twice), bisection where the secant leaves
 * the bracket; the bracket [a, b] always has the event not yet at a and already at b, and b is
 * returned (so the mode change it causes is already due there). */
static double locate_event(const ModelData *d, const StepCtx *c, const Segment *g, double h, int j,
                           double phi_h) {
    SegmentEnd e;
    double a = 0.0, b = h, fb = phi_h, x, fx;
    double fa = j == 3 ? (g->m.stuck_v ? d->f_v : g->m.sv * g->s[3])
                       : (g->m.stuck_w ? d->f_w : g->m.sw * g->s[4]);
    int side = 0, it;
    for (it = 0; it < WMR_EVENT_ITERATIONS && b - a > WMR_EVENT_TOLERANCE * h && fb != 0.0; it++) {
        x = fb != fa ? (a * fb - b * fa) / (fb - fa) : a;
        if (!(x > a && x < b)) x = 0.5 * (a + b);
        rk4(d, c, g, x, &e);
        fx = event_phi(d, g, &e, j);
        if (event_happened(g, j, fx)) {
            b = x;
            fb = fx;
            if (side == -1) fa *= 0.5;
            side = -1;
        } else {
            a = x;
            fa = fx;
            if (side == 1) fb *= 0.5;
            side = 1;
        }
    }
    return b;
}

static void commit(ModelData *d, const StepCtx *c, const SegmentEnd *e) {
    d->x = e->s[0];
    d->y = e->s[1];
    d->theta = e->s[2];
    d->v = e->s[3];
    d->omega = e->s[4];
    if (c->inductive) {
        d->i_R = e->iR;
        d->i_L = e->iL;
    }
}

/* One substep [t, t + h]: an RK4 step in the friction modes of its start; where a speed reaches 0
 * or a stuck speed breaks away inside it, the step is cut at that time (located to
 * WMR_EVENT_TOLERANCE of h), the speed set to exactly 0 and the rest integrated in the new modes
 * (at most WMR_MAX_EVENTS cuts per substep). */
static void substep(ModelData *d, const StepCtx *c, double t, double h) {
    Segment g;
    SegmentEnd e;
    int events = 0, j;
    while (h > 0) {
        begin_segment(d, c, t, &g);
        rk4(d, c, &g, h, &e);
        double tau = h;
        int hit = 0;
        if (events < WMR_MAX_EVENTS) {
            for (j = 3; j <= 4; j++) {
                if (!has_events(d, j)) continue;
                const double phi = event_phi(d, &g, &e, j);
                if (!event_happened(&g, j, phi)) continue;
                const double tj = locate_event(d, c, &g, h, j, phi);
                if (!hit || tj < tau) tau = tj;
                hit = 1;
            }
        }
        if (!hit) {
            commit(d, c, &e);
            return;
        }
        if (tau < h) rk4(d, c, &g, tau, &e);
        /* a sliding speed that has reached 0 is 0 (and the currents follow it) */
        for (j = 3; j <= 4; j++) {
            const int stuck = j == 3 ? g.m.stuck_v : g.m.stuck_w;
            if (has_events(d, j) && !stuck && event_happened(&g, j, event_phi(d, &g, &e, j)))
                e.s[j] = 0.0;
        }
        end_currents(d, c, &e);
        commit(d, c, &e);
        events++;
        t += tau;
        h -= tau;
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
    StepCtx c;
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
