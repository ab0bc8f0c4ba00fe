/* test_runtime.c -- standalone tests of fbg_simulate() with hand-written
 * model descriptors.
 *
 * Build (from the repository root):
 *   gcc -O2 -Wall -Wextra -Icsrc -I/usr/include/suitesparse csrc/test_runtime.c csrc/fbg_runtime.c csrc/fbg_inputs.c -lsundials_cvodes -lsundials_nvecserial -lsundials_sunmatrixdense -lsundials_sunlinsoldense -lsundials_sunmatrixband -lsundials_sunlinsolband -lsundials_sunmatrixsparse -lsundials_sunlinsolklu -lklu -lm -lpthread -o test_runtime
 *
 * Run:  ./test_runtime              (all tests)
 *       ./test_runtime --no-threads (skip the pthread test, e.g. under valgrind)
 *
 * The last line printed is "N passed, M failed"; the exit status is nonzero
 * if anything failed.
 */
#define _POSIX_C_SOURCE 200809L

#include <math.h>
#include <pthread.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <cvode/cvode.h> /* only for the CV_* flag values */

#include "fbg_runtime.h"

/* The models here have no derivatives for forward sensitivities (fbg_model.dfdp ...). */
#define NO_SENSITIVITIES {NULL, 0, NULL, NULL}, {NULL, 0, NULL, NULL}, {NULL, 0, NULL, NULL}, {NULL, 0, NULL, NULL}
#define NO_LU {NULL, NULL, 0, 0, NULL, NULL, NULL, 0}  /* no generated sparse LU */

/* ------------------------------------------------------------------ */
/* Minimal test harness.  Counters are per "suite" object so threads can */
/* count without sharing anything.                                       */
/* ------------------------------------------------------------------ */

typedef struct suite {
    int passed;
    int failed;
    const char *name;
} suite;

#define CHECK(s, cond, ...)                                          \
    do {                                                             \
        if (cond) {                                                  \
            (s)->passed++;                                           \
        } else {                                                     \
            (s)->failed++;                                           \
            printf("FAIL [%s] %s:%d: ", (s)->name, __FILE__, __LINE__); \
            printf(__VA_ARGS__);                                     \
            printf("\n");                                            \
        }                                                            \
    } while (0)

static fbg_options default_options(const double *atol, int n_atol)
{
    fbg_options o;
    memset(&o, 0, sizeof o);
    o.rtol = 1e-8;
    o.atol = atol;
    o.n_atol = n_atol;
    o.max_steps = 0; /* CVODE default */
    return o;
}

/* ------------------------------------------------------------------ */
/* Models                                                               */
/* ------------------------------------------------------------------ */

/* Exponential decay x' = -k x, p = {k}; output y = k x (the "flow"). */
static int decay_rhs(double t, const double *x, const double *p, double *xdot)
{
    (void)t;
    xdot[0] = -p[0] * x[0];
    return 0;
}
static int decay_out(double t, const double *x, const double *p, double *y)
{
    (void)t;
    y[0] = p[0] * x[0];
    return 0;
}
static const fbg_model decay_model = {1, 1, 1, decay_rhs, decay_out, NULL, 0, NULL, NULL, 0, NULL, NULL, 0, NULL, NULL, NO_SENSITIVITIES, 0, NO_LU};

/* Harmonic oscillator q' = v, v' = -w^2 q, p = {w}; output = energy. */
static int osc_rhs(double t, const double *x, const double *p, double *xdot)
{
    (void)t;
    xdot[0] = x[1];
    xdot[1] = -p[0] * p[0] * x[0];
    return 0;
}
static int osc_out(double t, const double *x, const double *p, double *y)
{
    (void)t;
    y[0] = 0.5 * (x[1] * x[1] + p[0] * p[0] * x[0] * x[0]);
    return 0;
}
static const fbg_model osc_model = {2, 1, 1, osc_rhs, osc_out, NULL, 0, NULL, NULL, 0, NULL, NULL, 0, NULL, NULL, NO_SENSITIVITIES, 0, NO_LU};

/* x' = -x, but the derivative is NaN for t > 1. */
static int nan_after_1_rhs(double t, const double *x, const double *p,
                           double *xdot)
{
    (void)p;
    xdot[0] = t > 1.0 ? NAN : -x[0];
    return 0;
}
static const fbg_model nan_model = {1, 0, 0, nan_after_1_rhs, NULL, NULL, 0, NULL, NULL, 0, NULL, NULL, 0, NULL, NULL, NO_SENSITIVITIES, 0, NO_LU};

/* Second derivative is infinite everywhere: must fail before integrating. */
static int inf_rhs(double t, const double *x, const double *p, double *xdot)
{
    (void)t;
    (void)p;
    xdot[0] = -x[0];
    xdot[1] = INFINITY * x[1];
    xdot[2] = NAN;
    return 0;
}
static const fbg_model inf_model = {3, 0, 0, inf_rhs, NULL, NULL, 0, NULL, NULL, 0, NULL, NULL, 0, NULL, NULL, NO_SENSITIVITIES, 0, NO_LU};

/* The RHS reports an unrecoverable failure for t > 0.5. */
static int fail_rhs(double t, const double *x, const double *p, double *xdot)
{
    (void)p;
    if (t > 0.5)
        return -7;
    xdot[0] = -x[0];
    return 0;
}
static const fbg_model fail_model = {1, 0, 0, fail_rhs, NULL, NULL, 0, NULL, NULL, 0, NULL, NULL, 0, NULL, NULL, NO_SENSITIVITIES, 0, NO_LU};

/* Outputs function that fails from t >= 1 on. */
static int failing_out(double t, const double *x, const double *p, double *y)
{
    (void)p;
    if (t >= 1.0)
        return -3;
    y[0] = x[0];
    return 0;
}
static const fbg_model failing_out_model = {1, 1, 1, decay_rhs, failing_out, NULL, 0, NULL, NULL, 0, NULL, NULL, 0, NULL, NULL, NO_SENSITIVITIES, 0, NO_LU};

/* Robertson's stiff chemical kinetics: the classic BDF test problem. */
static int robertson_rhs(double t, const double *x, const double *p,
                         double *xdot)
{
    (void)t;
    (void)p;
    xdot[0] = -0.04 * x[0] + 1e4 * x[1] * x[2];
    xdot[2] = 3e7 * x[1] * x[1];
    xdot[1] = -xdot[0] - xdot[2];
    return 0;
}
static const fbg_model robertson_model = {3, 0, 0, robertson_rhs, NULL, NULL, 0, NULL, NULL, 0, NULL, NULL, 0, NULL, NULL, NO_SENSITIVITIES, 0, NO_LU};

/* The analytic Jacobian of Robertson's problem in CSC order (the diagonal
 * entry (2,2) is stored as an explicit zero, as the generated code does). */
static const int robertson_colptr[4] = {0, 2, 5, 8};
static const int robertson_rowind[8] = {0, 1, 0, 1, 2, 0, 1, 2};
static int robertson_jac(double t, const double *x, const double *p, double *jx)
{
    (void)t; (void)p;
    jx[0] = -0.04;            jx[1] = 0.04;
    jx[2] = 1.0e4 * x[2];     jx[3] = -1.0e4 * x[2] - 6.0e7 * x[1];  jx[4] = 6.0e7 * x[1];
    jx[5] = 1.0e4 * x[1];     jx[6] = -1.0e4 * x[1];                 jx[7] = 0.0;
    return 0;
}
static const fbg_model robertson_jac_model = {3, 0, 0, robertson_rhs, NULL, robertson_jac, 8,
                                              robertson_colptr, robertson_rowind, 0, NULL, NULL, 0, NULL, NULL, NO_SENSITIVITIES, 0, NO_LU};

/* The same Jacobian without its structural zero (2,2): a pattern that lacks a diagonal entry, which
 * the sparse path's Newton matrix M = I - gamma J must add (fbg_runtime.c, merge_diagonal). */
static const int robertson_nodiag_colptr[4] = {0, 2, 5, 7};
static int robertson_nodiag_jac(double t, const double *x, const double *p, double *jx)
{
    double full[8];
    robertson_jac(t, x, p, full);
    memcpy(jx, full, 7 * sizeof(double));
    return 0;
}
static const fbg_model robertson_nodiag_model = {3, 0, 0, robertson_rhs, NULL, robertson_nodiag_jac, 7,
                                                 robertson_nodiag_colptr, robertson_rowind, 0, NULL, NULL, 0, NULL,
                                                 NULL, NO_SENSITIVITIES, 0, NO_LU};

/* Exact switching: x' = 1 until x reaches 1 (mode 0), then 2 (mode 1).  The mode is
 * p[0] (no parameters before it); the surface is g = x - 1. */
static int switch_rhs(double t, const double *x, const double *p, double *xdot)
{
    (void)t; (void)x;
    xdot[0] = p[0] != 0.0 ? 2.0 : 1.0;
    return 0;
}
static int switch_roots(double t, const double *x, const double *p, double *g)
{
    (void)t; (void)p;
    g[0] = x[0] - 1.0;
    return 0;
}
static int switch_modes(double t, const double *x, const double *p, double *modes)
{
    (void)t; (void)p;
    modes[0] = x[0] - 1.0 > 0.0 ? 1.0 : 0.0;
    return 0;
}
static const fbg_model switch_model = {1, 0, 0, switch_rhs, NULL, NULL, 0, NULL, NULL, 1, switch_roots,
                                       switch_modes, 0, NULL, NULL, NO_SENSITIVITIES, 0, NO_LU};

static void test_switching(suite *s)
{
    const double x0 = 0.0, atol = 1e-12, t_out[] = {0.5, 2.0, 3.0};
    double x[3], ev_t[4];
    int ev_k[4];
    fbg_options o = default_options(&atol, 1);
    fbg_stats st;
    int rc;

    o.rtol = 1e-10;
    o.event_times = ev_t;
    o.event_surfaces = ev_k;
    o.max_events = 4;
    rc = fbg_simulate(&switch_model, NULL, &x0, 0.0, t_out, 3, &o, x, NULL, &st);
    CHECK(s, rc == FBG_OK, "switching rc = %d (%s: %s)", rc, st.flag_name, st.message);
    CHECK(s, st.n_events == 1, "one event, got %ld", st.n_events);
    CHECK(s, st.n_events >= 1 && fabs(ev_t[0] - 1.0) < 1e-9 && ev_k[0] == 0,
          "event at t = 1 on surface 0 rising: t = %.17g, k = %d", ev_t[0], ev_k[0]);
    CHECK(s, fabs(x[0] - 0.5) < 1e-9 && fabs(x[1] - 3.0) < 1e-8 && fabs(x[2] - 5.0) < 1e-8,
          "x = %g %g %g (expected 0.5 3 5)", x[0], x[1], x[2]);
}

/* Sliding: x' = -1 above x = 1 and +1 below, so the trajectory is pushed onto the surface
 * from both sides; the runtime must say so instead of chattering through it. */
static int sliding_rhs(double t, const double *x, const double *p, double *xdot)
{
    (void)t; (void)x;
    xdot[0] = p[0] != 0.0 ? -1.0 : 1.0;
    return 0;
}
static const fbg_model sliding_model = {1, 0, 0, sliding_rhs, NULL, NULL, 0, NULL, NULL, 1, switch_roots,
                                        switch_modes, 0, NULL, NULL, NO_SENSITIVITIES, 0, NO_LU};

static void test_sliding(suite *s)
{
    const double x0 = 0.0, atol = 1e-12, t_out[] = {0.5, 2.0};
    double x[2];
    fbg_options o = default_options(&atol, 1);
    fbg_stats st;
    int rc = fbg_simulate(&sliding_model, NULL, &x0, 0.0, t_out, 2, &o, x, NULL, &st);
    CHECK(s, rc == FBG_ERR_CHATTER && strstr(st.message, "sliding") != NULL,
          "sliding reported: rc = %d (%s)", rc, st.message);
    CHECK(s, st.n_written == 1 && fabs(st.t_solver - 1.0) < 1e-8, "stopped at the surface: %d rows, t = %g",
          st.n_written, st.t_solver);
}

/* No states at all: y = a sin(t). */
static int stateless_out(double t, const double *x, const double *p, double *y)
{
    (void)x;
    y[0] = p[0] * sin(t);
    return 0;
}
static const fbg_model stateless_model = {0, 1, 1, NULL, stateless_out, NULL, 0, NULL, NULL, 0, NULL, NULL, 0, NULL, NULL, NO_SENSITIVITIES, 0, NO_LU};

/* ------------------------------------------------------------------ */
/* Tests                                                                */
/* ------------------------------------------------------------------ */

static void test_decay(suite *s)
{
    const double k = 1.3, x0 = 2.0, atol = 1e-12;
    const double t_out[] = {0.0, 0.0, 0.1, 0.5, 0.5, 1.0, 2.5, 5.0};
    enum { N = sizeof t_out / sizeof t_out[0] };
    double x[N], y[N];
    fbg_options o = default_options(&atol, 1);
    fbg_stats st;
    int i, rc;

    rc = fbg_simulate(&decay_model, &k, &x0, 0.0, t_out, N, &o, x, y, &st);
    CHECK(s, rc == FBG_OK, "decay rc = %d (%s: %s)", rc, st.flag_name,
          st.message);
    CHECK(s, st.flag == FBG_OK && st.n_written == N && st.t_reached == 5.0,
          "decay flag %d, n_written %d, t_reached %g", st.flag, st.n_written,
          st.t_reached);
    CHECK(s, x[0] == x0 && x[1] == x0, "rows at t0 must be x0 exactly");
    for (i = 0; i < N; i++) {
        double exact = x0 * exp(-k * t_out[i]);
        CHECK(s, fabs(x[i] - exact) <= 1e-6 * exact + 1e-10,
              "decay x(%g) = %.12g, exact %.12g", t_out[i], x[i], exact);
        CHECK(s, fabs(y[i] - k * x[i]) <= 1e-15 * fabs(y[i]),
              "decay output row %d", i);
    }
    CHECK(s, x[3] == x[4], "duplicate output time gives identical rows");
    CHECK(s, st.steps > 0 && st.rhs_evals >= st.steps && st.last_order >= 1 &&
                 st.last_order <= 5 && st.last_step > 0.0,
          "decay stats: steps %ld rhs %ld order %d h %g", st.steps,
          st.rhs_evals, st.last_order, st.last_step);
    CHECK(s, st.rhs_evals >= st.lin_rhs_evals,
          "rhs_evals includes lin_rhs_evals");

    /* stats == NULL is allowed: the return value still carries the flag. */
    rc = fbg_simulate(&decay_model, &k, &x0, 0.0, t_out, N, &o, x, y, NULL);
    CHECK(s, rc == FBG_OK, "decay with stats == NULL rc = %d", rc);
}

static void test_oscillator(suite *s)
{
    const double w = 2.0, x0[2] = {1.0, 0.0}, atol[2] = {1e-10, 1e-10};
    double t_out[21], x[21 * 2], y[21];
    fbg_options o = default_options(atol, 2);
    fbg_stats st;
    int i, rc;

    for (i = 0; i < 21; i++)
        t_out[i] = 0.5 * i;
    o.rtol = 1e-9;
    o.max_order = 5;
    o.h_max = 0.25;
    rc = fbg_simulate(&osc_model, &w, x0, 0.0, t_out, 21, &o, x, y, &st);
    CHECK(s, rc == FBG_OK, "oscillator rc = %d (%s: %s)", rc, st.flag_name,
          st.message);
    for (i = 0; i < 21; i++) {
        double q = cos(w * t_out[i]), v = -w * sin(w * t_out[i]);
        CHECK(s, fabs(x[2 * i] - q) < 1e-5 && fabs(x[2 * i + 1] - v) < 1e-5,
              "oscillator at t = %g: (%.9g, %.9g) vs (%.9g, %.9g)", t_out[i],
              x[2 * i], x[2 * i + 1], q, v);
        CHECK(s, fabs(y[i] - 0.5 * w * w) < 1e-5, "energy at t = %g is %.9g",
              t_out[i], y[i]);
    }
    CHECK(s, st.jac_evals > 0 && st.lin_rhs_evals > 0,
          "difference-quotient Jacobian used: jac %ld, lin rhs %ld",
          st.jac_evals, st.lin_rhs_evals);
}

static void test_robertson_solver(suite *s, const fbg_model *model, int linear_solver, const char *label)
{
    const double x0[3] = {1.0, 0.0, 0.0}, atol[3] = {1e-8, 1e-14, 1e-6};
    const double t_out[] = {0.4, 4.0, 40.0, 400.0, 4e3, 4e4, 4e5};
    enum { N = sizeof t_out / sizeof t_out[0] };
    double x[N * 3];
    fbg_options o = default_options(atol, 3);
    fbg_stats st;
    int i, rc;

    o.rtol = 1e-6;
    o.h_init = 1e-6;
    o.linear_solver = linear_solver;
    rc = fbg_simulate(model, NULL, x0, 0.0, t_out, N, &o, x, NULL,
                      &st);
    CHECK(s, rc == FBG_OK, "robertson (%s) rc = %d (%s: %s)", label, rc, st.flag_name,
          st.message);
    CHECK(s, st.linear_solver == (linear_solver == FBG_LINSOL_AUTO ? FBG_LINSOL_DENSE : linear_solver),
          "robertson (%s): linear solver used %d", label, st.linear_solver);
    if (model->jacobian != NULL)
        CHECK(s, st.band_upper == 2 && st.band_lower == 1, "robertson (%s): bandwidths %d %d", label,
              st.band_upper, st.band_lower);
    if (model->jacobian != NULL)
        CHECK(s, st.lin_rhs_evals == 0 && st.jac_evals > 0,
              "robertson (%s): analytic Jacobian used (jac %ld, lin rhs %ld)", label, st.jac_evals,
              st.lin_rhs_evals);
    /* Reference values at t = 0.4 from the CVODE example cvRoberts_dns. */
    CHECK(s, fabs(x[0] - 9.851712e-01) < 1e-5 && fabs(x[1] - 3.386380e-05) < 1e-8 &&
                 fabs(x[2] - 1.479493e-02) < 1e-5,
          "robertson at 0.4: %g %g %g", x[0], x[1], x[2]);
    for (i = 0; i < N; i++)
        CHECK(s, fabs(x[3 * i] + x[3 * i + 1] + x[3 * i + 2] - 1.0) < 1e-5,
              "robertson mass conservation at t = %g", t_out[i]);
    /* A stiff problem over 6 decades with BDF takes a few hundred steps;
     * an explicit method would need millions. */
    CHECK(s, st.steps < 2000, "robertson took %ld steps", st.steps);
}

static void test_robertson(suite *s)
{
    test_robertson_solver(s, &robertson_model, FBG_LINSOL_DENSE_FD, "dense, difference quotients");
    test_robertson_solver(s, &robertson_jac_model, FBG_LINSOL_DENSE, "dense, analytic");
    test_robertson_solver(s, &robertson_jac_model, FBG_LINSOL_KLU, "KLU, analytic");
    test_robertson_solver(s, &robertson_nodiag_model, FBG_LINSOL_KLU, "KLU, pattern without (2,2)");
    test_robertson_solver(s, &robertson_jac_model, FBG_LINSOL_BAND, "band, analytic");
    test_robertson_solver(s, &robertson_jac_model, FBG_LINSOL_AUTO, "auto");
}

/* A workspace restarts its SUNDIALS objects for the next run: every run through it must give,
 * bit for bit, what a run with objects of its own (fbg_simulate) gives, whatever ran before it
 * (other tolerances, step limits, order, tolerance vector, another linear solver). */
static int robertson_run(fbg_workspace *ws, int linear_solver, double rtol, int max_order, double h_max,
                         int n_atol, double *x, fbg_stats *st)
{
    const double x0[3] = {1.0, 0.0, 0.0}, atol[3] = {1e-8, 1e-14, 1e-6};
    const double t_out[] = {0.4, 4.0, 40.0, 400.0};
    fbg_options o = default_options(atol, n_atol);
    o.rtol = rtol;
    o.max_order = max_order;
    o.h_max = h_max;
    o.linear_solver = linear_solver;
    return fbg_simulate_in(ws, &robertson_jac_model, NULL, x0, 0.0, t_out, 4, &o, x, NULL, st);
}

/* x' = v (p[0]), the surface g = x (mode in p[1]): with v = 0 and x0 = 0 the state rests on it,
 * which CVODE marks as an inactive root function until g moves off zero. */
static int glide_rhs(double t, const double *x, const double *p, double *xdot)
{
    (void)t; (void)x;
    xdot[0] = p[0];
    return 0;
}
static int glide_roots(double t, const double *x, const double *p, double *g)
{
    (void)t; (void)p;
    g[0] = x[0];
    return 0;
}
static int glide_modes(double t, const double *x, const double *p, double *modes)
{
    (void)t; (void)p;
    modes[0] = x[0] > 0.0 ? 1.0 : 0.0;
    return 0;
}
static const fbg_model glide_model = {1, 1, 0, glide_rhs, NULL, NULL, 0, NULL, NULL, 1, glide_roots,
                                      glide_modes, 0, NULL, NULL, NO_SENSITIVITIES, 0, NO_LU};

/* A crossing right after the start of a run whose workspace last ran a state resting on the surface
 * (the root function inactive at the end): the new run must see it, as a fresh one does. */
static long glide_events(fbg_workspace *ws, double v, double x0)
{
    const double atol = 1e-12, t_out[] = {1.0};
    double x, ev_t[4];
    int ev_k[4];
    fbg_options o = default_options(&atol, 1);
    fbg_stats st;
    o.event_times = ev_t;
    o.event_surfaces = ev_k;
    o.max_events = 4;
    if (fbg_simulate_in(ws, &glide_model, &v, &x0, 0.0, t_out, 1, &o, &x, NULL, &st) != FBG_OK)
        return -1;
    return st.n_events;
}

static void test_workspace(suite *s)
{
    const int solvers[3] = {FBG_LINSOL_DENSE, FBG_LINSOL_KLU, FBG_LINSOL_BAND};
    fbg_workspace *ws = fbg_workspace_new();
    double fresh[12], again[12], other[12], ev_t[2][4], xs[2][3];
    const double x0 = 0.0, atol = 1e-12, t_out[] = {0.5, 2.0, 3.0};
    int ev_k[2][4], i, k, rc;
    fbg_stats st_fresh, st;

    CHECK(s, ws != NULL, "fbg_workspace_new");
    for (i = 0; ws != NULL && i < 3; i++) {
        rc = robertson_run(NULL, solvers[i], 1e-6, 0, 0.0, 3, fresh, &st_fresh);
        CHECK(s, rc == FBG_OK, "robertson fresh (solver %d) rc = %d", solvers[i], rc);
        for (k = 0; k < 3; k++) { /* the same run, after runs of other settings in the same workspace */
            if (k == 1)
                robertson_run(ws, solvers[i], 1e-9, 2, 0.5, 1, other, &st);
            if (k == 2)
                robertson_run(ws, solvers[(i + 1) % 3], 1e-4, 3, 0.0, 3, other, &st);
            rc = robertson_run(ws, solvers[i], 1e-6, 0, 0.0, 3, again, &st);
            CHECK(s, rc == FBG_OK && memcmp(fresh, again, sizeof fresh) == 0 && st.steps == st_fresh.steps &&
                     st.jac_evals == st_fresh.jac_evals && st.lin_setups == st_fresh.lin_setups,
                  "robertson (solver %d) through a workspace, run %d: the same as a fresh run (rc %d, steps %ld "
                  "against %ld)", solvers[i], k, rc, st.steps, st_fresh.steps);
        }
    }
    /* switching: the root functions start afresh (none left inactive by the run before) */
    for (k = 0; ws != NULL && k < 2; k++) {
        fbg_options o = default_options(&atol, 1);
        o.rtol = 1e-10;
        o.event_times = ev_t[k];
        o.event_surfaces = ev_k[k];
        o.max_events = 4;
        rc = fbg_simulate_in(ws, &switch_model, NULL, &x0, 0.0, t_out, 3, &o, xs[k], NULL, &st);
        CHECK(s, rc == FBG_OK && st.n_events == 1 && ev_k[k][0] == 0, "switching through a workspace, run %d: "
              "rc %d, %ld events", k, rc, st.n_events);
    }
    CHECK(s, ws != NULL && memcmp(xs[0], xs[1], sizeof xs[0]) == 0 && ev_t[0][0] == ev_t[1][0],
          "switching: the second run through the workspace is the first");
    if (ws != NULL) {
        long fresh_events = glide_events(NULL, 1.0, -1e-9), resting = glide_events(ws, 0.0, 0.0);
        long after_rest = glide_events(ws, 1.0, -1e-9);
        CHECK(s, fresh_events == 1 && resting == 0 && after_rest == 1,
              "a crossing at t = 1e-9 after a run resting on the surface: %ld events (fresh: %ld, resting run: %ld)",
              after_rest, fresh_events, resting);
    }
    fbg_workspace_free(ws);
    fbg_workspace_free(NULL);
}

/* A stiff linear heat line x_i' = k (x_{i-1} - 2 x_i + x_{i+1}) (ends held at 0) with a
 * tridiagonal Jacobian, p = {k}; the pattern is built by the test (no static state). */
enum { HEAT_N = 20 }; /* auto: band (12 <= n < 25, narrow band) */
static int heat_rhs(double t, const double *x, const double *p, double *xdot)
{
    int i;
    (void)t;
    for (i = 0; i < HEAT_N; i++)
        xdot[i] = p[0] * ((i > 0 ? x[i - 1] : 0.0) - 2.0 * x[i] + (i < HEAT_N - 1 ? x[i + 1] : 0.0));
    return 0;
}
static int heat_jac(double t, const double *x, const double *p, double *jx)
{
    int j, k = 0;
    (void)t; (void)x;
    for (j = 0; j < HEAT_N; j++) { /* column j: rows j-1, j, j+1 */
        if (j > 0)
            jx[k++] = p[0];
        jx[k++] = -2.0 * p[0];
        if (j < HEAT_N - 1)
            jx[k++] = p[0];
    }
    return 0;
}

static void test_band(suite *s)
{
    int colptr[HEAT_N + 1], rowind[3 * HEAT_N], bad_rowind[3 * HEAT_N], i, j, k = 0, rc;
    const double kappa = 400.0, atol = 1e-12, t_out[] = {0.01, 0.1, 1.0};
    const int solvers[4] = {FBG_LINSOL_DENSE, FBG_LINSOL_BAND, FBG_LINSOL_KLU, FBG_LINSOL_AUTO};
    double x0[HEAT_N], x[4][3 * HEAT_N], worst = 0.0, scale = 0.0;
    fbg_options o = default_options(&atol, 1);
    fbg_model heat = {HEAT_N, 1, 0, heat_rhs, NULL, heat_jac, 0, colptr, rowind, 0, NULL, NULL, 0, NULL, NULL, NO_SENSITIVITIES, 0, NO_LU};
    fbg_model no_jac = heat;
    fbg_stats st;

    for (j = 0; j < HEAT_N; j++) {
        colptr[j] = k;
        for (i = j - 1; i <= j + 1; i++)
            if (i >= 0 && i < HEAT_N)
                rowind[k++] = i;
        x0[j] = sin(3.14159 * (j + 1) / (HEAT_N + 1)) + 0.3 * sin(9.0 * (j + 1));
    }
    colptr[HEAT_N] = heat.jac_nnz = k;
    o.rtol = 1e-10;
    for (i = 0; i < 4; i++) {
        o.linear_solver = solvers[i];
        rc = fbg_simulate(&heat, &kappa, x0, 0.0, t_out, 3, &o, x[i], NULL, &st);
        CHECK(s, rc == FBG_OK, "heat line, solver %d: rc = %d (%s: %s)", solvers[i], rc, st.flag_name, st.message);
        CHECK(s, st.band_upper == 1 && st.band_lower == 1, "heat line bandwidths %d %d", st.band_upper,
              st.band_lower);
        CHECK(s, st.linear_solver == (solvers[i] == FBG_LINSOL_AUTO ? FBG_LINSOL_BAND : solvers[i]),
              "heat line: solver %d requested, %d used", solvers[i], st.linear_solver);
        CHECK(s, st.lin_rhs_evals == 0 && st.jac_evals > 0, "heat line, solver %d: analytic Jacobian",
              solvers[i]);
    }
    for (k = 0; k < 3 * HEAT_N; k++) {
        scale = fmax(scale, fabs(x[0][k]));
        for (i = 1; i < 4; i++)
            worst = fmax(worst, fabs(x[i][k] - x[0][k]));
    }
    CHECK(s, worst <= 1e-7 * scale, "band, KLU and auto agree with dense: worst difference %g", worst);

    /* Band without an analytic Jacobian: no bandwidths to use, a clear refusal. */
    no_jac.jacobian = NULL;
    no_jac.jac_colptr = NULL;
    no_jac.jac_rowind = NULL;
    no_jac.jac_nnz = 0;
    o.linear_solver = FBG_LINSOL_BAND;
    rc = fbg_simulate(&no_jac, &kappa, x0, 0.0, t_out, 3, &o, x[0], NULL, &st);
    CHECK(s, rc == FBG_ERR_BAD_INPUT && strstr(st.message, "FBG_LINSOL_BAND needs the bandwidths") != NULL,
          "band without a Jacobian: rc = %d (%s)", rc, st.message);
    CHECK(s, st.band_upper == -1 && st.band_lower == -1 && st.n_written == 0, "nothing done");
    /* A pattern that leaves the matrix is refused before anything is scattered. */
    memcpy(bad_rowind, rowind, sizeof rowind);
    bad_rowind[5] = HEAT_N;
    heat.jac_rowind = bad_rowind;
    rc = fbg_simulate(&heat, &kappa, x0, 0.0, t_out, 3, &o, x[0], NULL, &st);
    CHECK(s, rc == FBG_ERR_BAD_INPUT && strstr(st.message, "jac_rowind[5]") != NULL,
          "bad row index: rc = %d (%s)", rc, st.message);
    heat.jac_rowind = rowind;
    o.linear_solver = 7;
    rc = fbg_simulate(&heat, &kappa, x0, 0.0, t_out, 3, &o, x[0], NULL, &st);
    CHECK(s, rc == FBG_ERR_BAD_INPUT && strstr(st.message, "linear_solver = 7") != NULL,
          "unknown solver: rc = %d (%s)", rc, st.message);
    /* The profiling kernels take the band path too. */
    {
        double out[4];
        rc = fbg_profile_kernels(&heat, &kappa, 0.0, x0, FBG_LINSOL_BAND, 20, out);
        CHECK(s, rc == FBG_OK && out[1] > 0.0 && out[2] > 0.0 && out[3] > 0.0,
              "band kernels: rc %d, %g %g %g", rc, out[1], out[2], out[3]);
        rc = fbg_profile_kernels(&no_jac, &kappa, 0.0, x0, FBG_LINSOL_BAND, 20, out);
        CHECK(s, rc == FBG_ERR_BAD_INPUT, "band kernels without a Jacobian: rc %d", rc);
    }
}

static void test_nan_after_1(suite *s)
{
    const double x0 = 1.0, atol = 1e-10;
    const double t_out[] = {0.0, 0.5, 0.9, 1.5, 2.0};
    double x[5] = {-1, -1, -1, -1, -1};
    fbg_options o = default_options(&atol, 1);
    fbg_stats st;
    int rc;

    rc = fbg_simulate(&nan_model, NULL, &x0, 0.0, t_out, 5, &o, x, NULL, &st);
    CHECK(s, rc < 0 && rc > -100 && rc == st.flag,
          "nan model must fail with a CVODE flag, got %d", rc);
    CHECK(s, strncmp(st.flag_name, "CV_", 3) == 0, "flag name %s",
          st.flag_name);
    CHECK(s, strstr(st.message, "right-hand side produced a non-finite value "
                                "(NaN or Inf) at t = ") != NULL,
          "nan message: %s", st.message);
    CHECK(s, st.n_written == 3 && st.t_reached == 0.9,
          "nan model n_written %d t_reached %g", st.n_written, st.t_reached);
    CHECK(s, fabs(x[2] - exp(-0.9)) < 1e-6, "nan model x(0.9) = %g", x[2]);
    CHECK(s, x[3] == -1 && x[4] == -1, "rows after the failure untouched");
    CHECK(s, st.steps > 0, "stats filled on failure: steps %ld", st.steps);
    printf("  nan model: %s (%d): %s\n", st.flag_name, st.flag, st.message);
}

static void test_initial_rhs(suite *s)
{
    const double x0[3] = {1, 1, 1}, atol = 1e-8, t_out[] = {0, 1};
    double x[6];
    fbg_options o = default_options(&atol, 1);
    fbg_stats st;
    int rc = fbg_simulate(&inf_model, NULL, x0, 0.0, t_out, 2, &o, x, NULL,
                          &st);
    CHECK(s, rc == FBG_ERR_INITIAL_RHS, "inf model rc = %d", rc);
    CHECK(s, strstr(st.message, "xdot[1]") != NULL &&
                 strcmp(st.flag_name, "FBG_ERR_INITIAL_RHS") == 0,
          "initial rhs message: %s / %s", st.flag_name, st.message);
    CHECK(s, st.n_written == 0, "nothing written");
}

static void test_rhs_failure(suite *s)
{
    const double x0 = 1.0, atol = 1e-8, t_out[] = {0.25, 1.0};
    double x[2];
    fbg_options o = default_options(&atol, 1);
    fbg_stats st;
    int rc = fbg_simulate(&fail_model, NULL, &x0, 0.0, t_out, 2, &o, x, NULL,
                          &st);
    CHECK(s, rc == CV_RHSFUNC_FAIL && strcmp(st.flag_name, "CV_RHSFUNC_FAIL") == 0,
          "failing rhs: rc %d %s", rc, st.flag_name);
    CHECK(s, strstr(st.message, "returned -7") != NULL, "message: %s",
          st.message);
    CHECK(s, st.n_written == 1 && st.t_reached == 0.25, "n_written %d",
          st.n_written);
}

static void test_outputs_failure(suite *s)
{
    const double k = 1.0, x0 = 1.0, atol = 1e-8, t_out[] = {0, 0.5, 1.0, 2.0};
    double x[4], y[4];
    fbg_options o = default_options(&atol, 1);
    fbg_stats st;
    int rc = fbg_simulate(&failing_out_model, &k, &x0, 0.0, t_out, 4, &o, x,
                          y, &st);
    CHECK(s, rc == FBG_ERR_OUTPUTS, "outputs failure rc = %d", rc);
    CHECK(s, st.n_written == 2 && st.t_reached == 0.5 &&
                 strstr(st.message, "t_out[2]") != NULL,
          "outputs failure: n_written %d, %s", st.n_written, st.message);
    CHECK(s, st.steps > 0, "stats filled after outputs failure");
}

static void test_too_much_work(suite *s)
{
    const double k = 1.0, x0 = 1.0, atol = 1e-12, t_out[] = {0.0, 100.0};
    double x[2], y[2];
    fbg_options o = default_options(&atol, 1);
    fbg_stats st;
    int rc;

    o.rtol = 1e-10;
    o.max_steps = 5;
    rc = fbg_simulate(&decay_model, &k, &x0, 0.0, t_out, 2, &o, x, y, &st);
    CHECK(s, rc == CV_TOO_MUCH_WORK, "max_steps: rc = %d", rc);
    CHECK(s, strcmp(st.flag_name, "CV_TOO_MUCH_WORK") == 0, "flag name %s",
          st.flag_name);
    CHECK(s, strstr(st.message, "mxstep") != NULL &&
                 strstr(st.message, "reached t = ") != NULL,
          "too much work message: %s", st.message);
    CHECK(s, st.steps == 5 && st.n_written == 1 && st.t_reached == 0.0,
          "steps %ld n_written %d", st.steps, st.n_written);
    printf("  max_steps: %s (%d): %s\n", st.flag_name, st.flag, st.message);
}

static void test_stateless(suite *s)
{
    const double a = 3.0, atol = 1e-8, t_out[] = {0.0, 1.0, 2.0};
    double y[3];
    fbg_options o = default_options(&atol, 1);
    fbg_stats st;
    int rc = fbg_simulate(&stateless_model, &a, NULL, 0.0, t_out, 3, &o, NULL,
                          y, &st);
    CHECK(s, rc == FBG_OK && st.n_written == 3 && y[2] == 3.0 * sin(2.0),
          "stateless model rc %d: %s", rc, st.message);
}

/* Each bad input must be rejected with FBG_ERR_BAD_INPUT and a message
 * containing `expect`. */
static void expect_bad(suite *s, const char *what, const fbg_model *m,
                       const double *p, const double *x0, double t0,
                       const double *t_out, int n_out, const fbg_options *o,
                       double *x, double *y, const char *expect)
{
    fbg_stats st;
    int rc = fbg_simulate(m, p, x0, t0, t_out, n_out, o, x, y, &st);
    CHECK(s, rc == FBG_ERR_BAD_INPUT && st.flag == FBG_ERR_BAD_INPUT &&
                 strcmp(st.flag_name, "FBG_ERR_BAD_INPUT") == 0,
          "%s: rc %d", what, rc);
    CHECK(s, strstr(st.message, expect) != NULL,
          "%s: message '%s' lacks '%s'", what, st.message, expect);
    CHECK(s, st.n_written == 0 && st.steps == 0, "%s: nothing done", what);
}

static void test_bad_input(suite *s)
{
    const double k = 1.0, x0 = 1.0, atol = 1e-8, atol2[2] = {1e-8, -1.0};
    const double osc_x0[2] = {1.0, NAN}, osc_ok[2] = {1.0, 0.0};
    const double decreasing[] = {0.0, 1.0, 0.5, 2.0};
    const double nan_t[] = {0.0, NAN};
    const double good_t[] = {0.0, 1.0};
    const double nan_p = NAN;
    double x[8], y[8];
    fbg_options o = default_options(&atol, 1), bad;

    expect_bad(s, "decreasing t_out", &decay_model, &k, &x0, 0.0, decreasing,
               4, &o, x, y, "t_out[2]");
    expect_bad(s, "t_out before t0", &decay_model, &k, &x0, 0.5, good_t, 2,
               &o, x, y, "t_out[0]");
    expect_bad(s, "nan t_out", &decay_model, &k, &x0, 0.0, nan_t, 2, &o, x, y,
               "t_out[1]");
    expect_bad(s, "nan x0", &osc_model, &k, osc_x0, 0.0, good_t, 2, &o, x, y,
               "x0[1]");
    expect_bad(s, "nan param", &decay_model, &nan_p, &x0, 0.0, good_t, 2, &o,
               x, y, "params[0]");
    expect_bad(s, "null model", NULL, &k, &x0, 0.0, good_t, 2, &o, x, y,
               "model is NULL");
    expect_bad(s, "negative n_out", &decay_model, &k, &x0, 0.0, good_t, -1,
               &o, x, y, "n_out");
    expect_bad(s, "null options", &decay_model, &k, &x0, 0.0, good_t, 2, NULL,
               x, y, "options");
    expect_bad(s, "null y_out", &decay_model, &k, &x0, 0.0, good_t, 2, &o, x,
               NULL, "y_out");

    bad = o;
    bad.rtol = -1e-6;
    expect_bad(s, "negative rtol", &decay_model, &k, &x0, 0.0, good_t, 2, &bad,
               x, y, "rtol");
    bad = o;
    bad.rtol = INFINITY;
    expect_bad(s, "infinite rtol", &decay_model, &k, &x0, 0.0, good_t, 2, &bad,
               x, y, "rtol");
    bad = default_options(atol2, 2);
    expect_bad(s, "negative atol[1]", &osc_model, &k, osc_ok, 0.0, good_t, 2,
               &bad, x, y, "atol[1]");
    bad = default_options(atol2, 2);
    expect_bad(s, "n_atol mismatch", &decay_model, &k, &x0, 0.0, good_t, 2,
               &bad, x, y, "n_atol");
    bad = o;
    bad.max_order = 6;
    expect_bad(s, "max_order 6", &decay_model, &k, &x0, 0.0, good_t, 2, &bad,
               x, y, "max_order");
}

/* ------------------------------------------------------------------ */
/* Threads: several simulations at once must give exactly the results of */
/* the same simulations run alone, and keep their error messages apart.  */
/* ------------------------------------------------------------------ */

enum { THREAD_ITERS = 40, TN = 11 };

typedef struct thread_job {
    suite s;
    int kind; /* 0 decay, 1 oscillator, 2 NaN model, 3 too much work */
    double ref_x[TN * 2];
    double ref_y[TN];
} thread_job;

static int run_job(int kind, double *x, double *y, fbg_stats *st)
{
    static const double t_out[TN] = {0, 0.3, 0.6, 0.9, 1.2, 1.5,
                                     1.8, 2.1, 2.4, 2.7, 3.0};
    const double k = 0.7, w = 3.0, x0 = 1.5, osc_x0[2] = {1.0, 0.0};
    const double atol[2] = {1e-10, 1e-10};
    fbg_options o = default_options(atol, 1);

    switch (kind) {
    case 0:
        return fbg_simulate(&decay_model, &k, &x0, 0.0, t_out, TN, &o, x, y,
                            st);
    case 1:
        o.n_atol = 2;
        return fbg_simulate(&osc_model, &w, osc_x0, 0.0, t_out, TN, &o, x, y,
                            st);
    case 2:
        return fbg_simulate(&nan_model, NULL, &x0, 0.0, t_out, TN, &o, x,
                            NULL, st);
    default:
        o.max_steps = 3;
        return fbg_simulate(&decay_model, &k, &x0, 0.0, t_out, TN, &o, x, y,
                            st);
    }
}

static void *thread_main(void *arg)
{
    thread_job *job = (thread_job *)arg;
    int it;

    for (it = 0; it < THREAD_ITERS; it++) {
        double x[TN * 2], y[TN];
        fbg_stats st;
        int rc;
        memset(x, 0, sizeof x);
        memset(y, 0, sizeof y);
        rc = run_job(job->kind, x, y, &st);
        switch (job->kind) {
        case 0:
        case 1:
            CHECK(&job->s, rc == FBG_OK, "thread kind %d rc %d: %s", job->kind,
                  rc, st.message);
            CHECK(&job->s,
                  memcmp(x, job->ref_x, sizeof x) == 0 &&
                      memcmp(y, job->ref_y, sizeof y) == 0,
                  "thread kind %d: result differs from the serial run",
                  job->kind);
            break;
        case 2:
            CHECK(&job->s, rc < 0 && strstr(st.message, "non-finite") != NULL,
                  "thread NaN model: rc %d %s", rc, st.message);
            break;
        default:
            CHECK(&job->s, rc == CV_TOO_MUCH_WORK &&
                               strstr(st.message, "mxstep") != NULL &&
                               strstr(st.message, "non-finite") == NULL,
                  "thread too-much-work: rc %d %s", rc, st.message);
            break;
        }
    }
    return NULL;
}

static void test_threads(suite *s)
{
    static const char *names[4] = {"thread-decay", "thread-osc", "thread-nan",
                                   "thread-mxstep"};
    thread_job jobs[4];
    pthread_t tid[4];
    int i;

    for (i = 0; i < 4; i++) {
        fbg_stats st;
        memset(&jobs[i], 0, sizeof jobs[i]);
        jobs[i].kind = i;
        jobs[i].s.name = names[i];
        /* Serial reference run. */
        run_job(i, jobs[i].ref_x, jobs[i].ref_y, &st);
    }
    /* The references themselves must be right. */
    CHECK(s, fabs(jobs[0].ref_x[TN - 1] - 1.5 * exp(-0.7 * 3.0)) < 1e-6,
          "decay reference x(3) = %g", jobs[0].ref_x[TN - 1]);
    CHECK(s, fabs(jobs[1].ref_x[2 * (TN - 1)] - cos(9.0)) < 1e-5,
          "oscillator reference q(3) = %g", jobs[1].ref_x[2 * (TN - 1)]);

    for (i = 0; i < 4; i++)
        CHECK(s, pthread_create(&tid[i], NULL, thread_main, &jobs[i]) == 0,
              "pthread_create %d", i);
    for (i = 0; i < 4; i++) {
        pthread_join(tid[i], NULL);
        s->passed += jobs[i].s.passed;
        s->failed += jobs[i].s.failed;
    }
}

/* Tabulated inputs: x' = u(t) - p[0] x with u = p[1] (the model's one input), from x = 0.  A held
 * table u = 1 on [0, 0.3), -2 on [0.3, 1.7), 0.5 from 1.7 on (its breakpoints between the output
 * times) gives the closed form x = sum_k dU_k (1 - exp(-(t - t_k))) over the jumps before t (k = 1);
 * a linear table u = 2 t on [0, 2] (held at 4 after 2) gives x = 2 (t - 1 + exp(-t)) up to t = 2. */
static int driven_rhs(double t, const double *x, const double *p, double *xdot)
{
    (void)t;
    xdot[0] = p[1] - p[0] * x[0];
    return 0;
}
static const fbg_model driven_model = {1, 2, 0, driven_rhs, NULL, NULL, 0, NULL, NULL, 0, NULL, NULL, 0, NULL, NULL, NO_SENSITIVITIES, 1, NO_LU};

static double held_response(double t)
{
    const double tk[3] = {0.0, 0.3, 1.7}, jump[3] = {1.0, -3.0, 2.5};
    double x = 0.0;
    for (int k = 0; k < 3; k++)
        if (t >= tk[k])
            x += jump[k] * (1.0 - exp(-(t - tk[k])));
    return x;
}

static void test_inputs(suite *s)
{
    const double p[2] = {1.0, 0.0}, x0 = 0.0, atol = 1e-12, t_out[3] = {1.0, 2.0, 3.0};
    const double th[3] = {0.0, 0.3, 1.7}, vh[3] = {1.0, -2.0, 0.5}, tl[2] = {0.0, 2.0}, vl[2] = {0.0, 4.0};
    fbg_input_table held = {3, FBG_INPUT_HOLD, th, vh}, ramp = {2, FBG_INPUT_LINEAR, tl, vl};
    fbg_input_table unsorted = {3, FBG_INPUT_HOLD, t_out, vh};
    double x[3], tb[3] = {0.0, 0.5, 0.5};
    fbg_options o = default_options(&atol, 1);
    fbg_stats st;
    int rc;

    o.rtol = 1e-10;
    o.inputs = &held;
    rc = fbg_simulate(&driven_model, p, &x0, 0.0, t_out, 3, &o, x, NULL, &st);
    CHECK(s, rc == FBG_OK, "held input rc = %d (%s)", rc, st.message);
    for (int i = 0; i < 3; i++)
        CHECK(s, fabs(x[i] - held_response(t_out[i])) < 1e-8, "held input: x(%g) = %.12g, expected %.12g",
              t_out[i], x[i], held_response(t_out[i]));
    o.inputs = &ramp;
    rc = fbg_simulate(&driven_model, p, &x0, 0.0, t_out, 2, &o, x, NULL, &st);
    CHECK(s, rc == FBG_OK && fabs(x[0] - 2.0 * exp(-1.0)) < 1e-8 && fabs(x[1] - 2.0 * (1.0 + exp(-2.0))) < 1e-8,
          "linear input: x = %.12g %.12g (rc %d)", x[0], x[1], rc);
    unsorted.t = tb;
    o.inputs = &unsorted;
    rc = fbg_simulate(&driven_model, p, &x0, 0.0, t_out, 3, &o, x, NULL, &st);
    CHECK(s, rc == FBG_ERR_BAD_INPUT && strstr(st.message, "not increasing") != NULL,
          "a table with repeated times is refused: rc = %d (%s)", rc, st.message);
}

int main(int argc, char **argv)
{
    suite s = {0, 0, "main"};
    int threads = !(argc > 1 && strcmp(argv[1], "--no-threads") == 0);

    printf("decay\n");
    test_decay(&s);
    printf("oscillator\n");
    test_oscillator(&s);
    printf("switching (roots and modes)\n");
    test_switching(&s);
    test_sliding(&s);
    printf("robertson (stiff)\n");
    test_robertson(&s);
    printf("band (heat line)\n");
    test_band(&s);
    printf("workspace (objects kept between runs)\n");
    test_workspace(&s);
    printf("NaN after t > 1\n");
    test_nan_after_1(&s);
    printf("non-finite initial RHS\n");
    test_initial_rhs(&s);
    printf("failing RHS\n");
    test_rhs_failure(&s);
    printf("failing outputs\n");
    test_outputs_failure(&s);
    printf("max_steps too small\n");
    test_too_much_work(&s);
    printf("model without states\n");
    test_stateless(&s);
    printf("bad input\n");
    test_bad_input(&s);
    printf("tabulated inputs\n");
    test_inputs(&s);
    if (threads) {
        printf("threads\n");
        test_threads(&s);
    }

    printf("%d passed, %d failed\n", s.passed, s.failed);
    return s.failed == 0 ? 0 : 1;
}
