/*
 * WMRPlant -- model configuration: identity, value references, model data.
 *
 * One differential-drive wheeled mobile robot (kinematics, rigid body, two DC
 * motors, viscous + Coulomb friction, the paper's disturbance).  The equations
 * and the integration scheme are those of plant_fmus/reference.py; see model.c.
 *
 * The value references below must match modelDescription.xml (index = vr + 1);
 * tests/test_plant_fmu.py checks that they do.
 */
#ifndef WMRPLANT_CONFIG_H
#define WMRPLANT_CONFIG_H

#define MODEL_IDENTIFIER WMRPlant
#define MODEL_NAME "WMRPlant"
#define MODEL_GUID "{7afb0e38-15c4-4c11-9564-3ef1593ae733}"

/* Version of the serialized FMU state layout (bump when ModelData changes). */
#define WMR_STATE_VERSION 1u

/* Upper bound on internal substeps per fmi2DoStep (keeps a host from hanging
 * on an absurd communicationStepSize / h_max ratio). */
#define WMR_MAX_SUBSTEPS 100000000.0

/* Friction events inside a substep (a speed reaching 0, a stuck speed breaking away): at most
 * WMR_MAX_EVENTS cuts per substep, each located by at most WMR_EVENT_ITERATIONS RK4 trials to
 * WMR_EVENT_TOLERANCE of the substep. */
#define WMR_MAX_EVENTS 8
#define WMR_EVENT_ITERATIONS 100
#define WMR_EVENT_TOLERANCE 1e-12

typedef enum {
    vr_time = 0,

    /* inputs */
    vr_u_R = 1,
    vr_u_L = 2,

    /* outputs */
    vr_x = 3,
    vr_y = 4,
    vr_theta = 5,
    vr_v = 6,
    vr_omega = 7,
    vr_omega_R = 8,
    vr_omega_L = 9,
    vr_i_R = 10,
    vr_i_L = 11,

    /* parameters */
    vr_m = 12,
    vr_J = 13,
    vr_R = 14,
    vr_r = 15,
    vr_r_a = 16,
    vr_L_a = 17,
    vr_k_b = 18,
    vr_k_tau = 19,
    vr_n_g = 20,
    vr_b_v = 21,
    vr_b_w = 22,
    vr_f_v = 23,
    vr_f_w = 24,
    vr_d_v = 25,
    vr_d_w = 26,
    vr_u_max = 27,
    vr_h_max = 28,

    /* initial state (parameters) */
    vr_x0 = 29,
    vr_y0 = 30,
    vr_theta0 = 31,
    vr_v0 = 32,
    vr_omega0 = 33,

    NUMBER_OF_VARIABLES = 34
} ValueReference;

/* Everything that defines the continuation of a simulation: inputs,
 * parameters and the integrator state.  Plain doubles only, so that an FMU
 * state is a byte copy and a restored state continues bit-identically. */
typedef struct {
    /* inputs [V] (as set; clipped to +-u_max when used) */
    double u_R, u_L;

    /* parameters, SI units */
    double m;      /* mass [kg] */
    double J;      /* yaw inertia [kg m2] */
    double R;      /* half wheel track [m] */
    double r;      /* wheel radius [m] */
    double r_a;    /* armature resistance [Ohm] */
    double L_a;    /* armature inductance [H]; 0 = algebraic currents */
    double k_b;    /* back-EMF constant [V s/rad] */
    double k_tau;  /* torque constant [N m/A] */
    double n_g;    /* gear ratio [1] */
    double b_v;    /* viscous friction, translation [N s/m] */
    double b_w;    /* viscous friction, rotation [N m s/rad] */
    double f_v;    /* Coulomb friction, translation [N] */
    double f_w;    /* Coulomb friction, rotation [N m] */
    double d_v;    /* disturbance amplitude d_v sin t [N] */
    double d_w;    /* disturbance amplitude d_w cos t [N m] */
    double u_max;  /* supply limit [V]; 0 = off */
    double h_max;  /* internal solver step [s] */

    /* initial state */
    double x0, y0, theta0, v0, omega0;

    /* state */
    double x, y, theta, v, omega;
    double i_R, i_L;   /* armature currents: a state only when L_a > 0 */
} ModelData;

#endif /* WMRPLANT_CONFIG_H */
