/* fbg_runtime.c -- the CVODE integration loop behind fbg_simulate().
 *
 * See fbg_runtime.h for the contract.  Design notes:
 *
 *  - Solver: CVODE, BDF, default Newton nonlinear solver.  Bond-graph models
 *    are frequently stiff, hence BDF.  Direct linear solvers: dense with
 *    CVODE's difference-quotient Jacobian, or, with the model's analytic
 *    Jacobian (nonzeros in CSC order), dense, band (half-bandwidths taken
 *    from the CSC pattern) or sparse KLU; see choose_linear_solver().
 *
 *  - No global or static mutable state.  Every call owns its SUNContext,
 *    vectors, matrix, linear solver and CVODE memory (or borrows them from
 *    the caller's workspace, fbg_simulate_in), and everything the
 *    callbacks need (model, parameters, diagnostics, the last error message)
 *    lives in a struct fbg_run on the caller's stack that is handed to CVODE
 *    as user data / error-handler data.  Two threads can therefore simulate
 *    at the same time.
 *
 *  - SUNDIALS 6 vs 7 (selected by SUNDIALS_VERSION_MAJOR):
 *      * SUNContext_Create takes a NULL communicator in 6 and SUN_COMM_NULL
 *        in 7;
 *      * error messages are captured with CVodeSetErrHandlerFn in 6 (the
 *        handler belongs to the CVODE memory) and with
 *        SUNContext_PushErrHandler in 7 (the handler belongs to the context;
 *        the default stderr logger is cleared first so that the library stays
 *        quiet, as installing a handler does in 6).
 *    Only the sunrealtype / sunbooleantype spellings are used; both versions
 *    have them.
 */
/* clock_gettime (POSIX) for profiling, also under -std=c99 */
#ifndef _POSIX_C_SOURCE
#define _POSIX_C_SOURCE 199309L
#endif
#include "fbg_runtime.h"
#include "fbg_inputs.h"

#include <float.h>
#include <math.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include <sundials/sundials_config.h>
#include <sundials/sundials_types.h>
#include <sundials/sundials_context.h>
#include <cvodes/cvodes.h> /* CVODE with forward sensitivities */
#include <nvector/nvector_serial.h>
#include <sunmatrix/sunmatrix_dense.h>
#include <sunlinsol/sunlinsol_dense.h>
#include <sunmatrix/sunmatrix_band.h>
#include <sunlinsol/sunlinsol_band.h>
#include <sunmatrix/sunmatrix_sparse.h>
#include <sunlinsol/sunlinsol_klu.h>

#if !defined(SUNDIALS_VERSION_MAJOR) || SUNDIALS_VERSION_MAJOR < 6
#error "fbg_runtime needs SUNDIALS 6 or newer (the SUNContext API)"
#endif

/* The model functions take double arrays and we hand them CVODE's vector data
 * directly, so sunrealtype must be double. */
#if !defined(SUNDIALS_DOUBLE_PRECISION)
#error "fbg_runtime needs SUNDIALS built with double precision (sunrealtype == double)"
#endif

#if SUNDIALS_VERSION_MAJOR >= 7
#include <sundials/sundials_errors.h>
#define FBG_SUN_COMM_NULL SUN_COMM_NULL
#else
#define FBG_SUN_COMM_NULL NULL
#endif

#if defined(__GNUC__)
#define FBG_PRINTF(fmt_idx, arg_idx) \
    __attribute__((format(printf, fmt_idx, arg_idx)))
#else
#define FBG_PRINTF(fmt_idx, arg_idx)
#endif

/* CVODE's default maximum number of internal steps per output interval. */
#define FBG_DEFAULT_MAX_STEPS 500L

/* Per-call state shared with the CVODE callbacks (user data).  It lives on
 * fbg_simulate's stack; nothing here is shared between calls. */
typedef struct fbg_run {
    const fbg_model *model;
    const double *params;
    int linear_solver;   /* FBG_LINSOL_* in use */
    int band_upper, band_lower; /* half-bandwidths of the Jacobian's pattern (-1: none) */
    double *jx;          /* nonzeros of the analytic Jacobian (dense, band and sparse paths) */
    struct fbg_newton_layout *newton; /* sparse paths: where J's nonzeros and the diagonal sit in M */
    double *pbuf;        /* parameters followed by the modes (models with switching or input tables) */
    fbg_input_run inputs; /* the input tables and the piece between their breakpoints (fbg_inputs.c) */
    int profile;         /* time the callbacks */
    double time_rhs, time_jac;

    /* Non-finite derivatives seen during the current CVode() call (reset
     * before each call, so a failure is only blamed on values produced while
     * integrating the failing interval).  The last occurrence is kept: it is
     * the one closest to where the model stops being evaluable. */
    long nonfinite_count;
    double nonfinite_t;
    int nonfinite_index;
    double nonfinite_value;

    /* Nonzero returns of model->rhs during the current CVode() call. */
    long rhs_fail_count;
    int rhs_fail_code;
    double rhs_fail_t;

    /* Last error message reported by SUNDIALS (bounded, NUL-terminated). */
    int have_cv_msg;
    char cv_msg[320];

    /* Switching (models with n_modes > 0): CVODE's root flags, the surfaces being settled, probe
     * space for settle_modes (2 n + 2 n_modes), the modes before a switch; for the surfaces of time
     * alone their derivatives (4 n_timed) and which of them the scan has given up on. */
    int *rootsfound, *on_surface;
    double *work, *modes_before;
    double *timed_d;
    int *timed_off;
    int *timed_slot;     /* for each surface its index among timed_surfaces, or -1 */
    long *timed_counts;  /* per timed surface: samples, and samples at the smallest spacing */

    struct fbg_sens_run *sens;  /* forward sensitivities (NULL: none), "Forward sensitivities" below */
    double *refine_modes;       /* the modes at the start of the output interval (refinement) */
    double *refine_lo, *refine_hi; /* per invariant: the least and greatest value on the rows so far */
} fbg_run;

/* Forward sensitivities, defined below: where CVODE is, and the restart at a switch. */
static int sens_fetch(fbg_run *run, fbg_stats *st, void *mem, double t);
static int sens_restart(fbg_run *run, fbg_stats *st, void *mem, double t, const double *x);

/* The switching events of one output interval, for the chatter guard and its message. */
typedef struct fbg_interval {
    double t_start, t_end;  /* the output times around it */
    long events;
    long instants;          /* distinct times of its events (surfaces may switch together) */
    double first_t, last_t; /* first and last event in it */
    double last_gap;        /* time between the last two of those instants */
    int last_surface;
} fbg_interval;

/* ------------------------------------------------------------------ */
/* Small helpers                                                        */
/* ------------------------------------------------------------------ */

static double now_seconds(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

static void set_message(fbg_stats *st, const char *fmt, ...) FBG_PRINTF(2, 3);

static void set_message(fbg_stats *st, const char *fmt, ...)
{
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(st->message, sizeof st->message, fmt, ap);
    va_end(ap);
}

static void set_flag(fbg_stats *st, int flag, const char *name)
{
    st->flag = flag;
    snprintf(st->flag_name, sizeof st->flag_name, "%s", name);
}

/* Record a CVODE flag together with CVODE's name for it.  The name string is
 * malloc'ed by SUNDIALS, so it is copied and freed here. */
static void set_cvode_flag(fbg_stats *st, int flag)
{
    char *name = CVodeGetReturnFlagName((long int)flag);
    set_flag(st, flag, name != NULL ? name : "CV_UNKNOWN_FLAG");
    free(name);
}

static void reset_interval_diagnostics(fbg_run *run)
{
    run->nonfinite_count = 0;
    run->rhs_fail_count = 0;
}

/* The tabulated inputs at t, into their slots of pbuf (nothing without tables). */
static void inputs_at(fbg_run *run, double t)
{
    if (run->inputs.n > 0)
        fbg_inputs_write(&run->inputs, t, run->pbuf);
}

/* ------------------------------------------------------------------ */
/* CVODE callbacks                                                      */
/* ------------------------------------------------------------------ */

/* RHS wrapper: forwards to the model, passes its return code through
 * (positive = recoverable, negative = fatal), and turns non-finite
 * derivatives into a recoverable failure so CVODE retries with a smaller
 * step instead of propagating NaN into the solution history. */
static int fbg_cvode_rhs(sunrealtype t, N_Vector y, N_Vector ydot,
                         void *user_data)
{
    fbg_run *run = (fbg_run *)user_data;
    const double *x = N_VGetArrayPointer(y);
    double *xdot = N_VGetArrayPointer(ydot);
    int n = run->model->n_states;
    double start = run->profile ? now_seconds() : 0.0;
    int rc, i;

    inputs_at(run, t);
    rc = run->model->rhs(t, x, run->params, xdot);

    if (run->profile)
        run->time_rhs += now_seconds() - start;

    if (rc != 0) {
        run->rhs_fail_count++;
        run->rhs_fail_code = rc;
        run->rhs_fail_t = t;
        return rc;
    }
    for (i = 0; i < n; i++) {
        if (!isfinite(xdot[i])) {
            run->nonfinite_count++;
            run->nonfinite_t = t;
            run->nonfinite_index = i;
            run->nonfinite_value = xdot[i];
            return 1;
        }
    }
    return 0;
}

/* J's nonzeros at (t, y) into run->jx (timed with the profile); 1 (recoverable) if one of them
 * is not finite, the model's code if it fails. */
static int evaluate_jacobian_values(fbg_run *run, double t, N_Vector y)
{
    const fbg_model *m = run->model;
    double start = run->profile ? now_seconds() : 0.0;
    int k, rc;
    inputs_at(run, t);
    rc = m->jacobian(t, N_VGetArrayPointer(y), run->params, run->jx);
    if (run->profile)
        run->time_jac += now_seconds() - start;
    if (rc != 0)
        return rc;
    for (k = 0; k < m->jac_nnz; k++)
        if (!isfinite(run->jx[k]))
            return 1; /* recoverable: CVODE retries with a smaller step */
    return 0;
}

/* CVODE Jacobian callback of the dense and band solvers: the generated function writes the
 * nonzeros in CSC order (run->jx), scattered here into the matrix's columns.  The sparse solvers
 * get M = I - gamma J from fbg_cvode_linsys instead. */
static int fbg_cvode_jac(sunrealtype t, N_Vector y, N_Vector fy, SUNMatrix J,
                         void *user_data, N_Vector tmp1, N_Vector tmp2,
                         N_Vector tmp3)
{
    fbg_run *run = (fbg_run *)user_data;
    const fbg_model *m = run->model;
    const double *values = run->jx;
    int n = m->n_states, j, k, rc;
    (void)fy; (void)tmp1; (void)tmp2; (void)tmp3;
    if ((rc = evaluate_jacobian_values(run, t, y)) != 0)
        return rc;
    if (run->linear_solver == FBG_LINSOL_BAND) {
        SUNMatZero(J);
        for (j = 0; j < n; j++) {
            double *column = SUNBandMatrix_Column(J, (sunindextype)j); /* column[i - j] = J(i, j) */
            for (k = m->jac_colptr[j]; k < m->jac_colptr[j + 1]; k++)
                column[m->jac_rowind[k] - j] = values[k];
        }
    } else {
        double *dense = SUNDenseMatrix_Data(J);
        memset(dense, 0, (size_t)n * (size_t)n * sizeof(double));
        for (j = 0; j < n; j++)
            for (k = m->jac_colptr[j]; k < m->jac_colptr[j + 1]; k++)
                dense[(size_t)j * (size_t)n + (size_t)m->jac_rowind[k]] = values[k];
    }
    return 0;
}

/* The sparse Newton matrix M = I - gamma J (KLU and the generated LU): its CSC pattern is J's
 * and the whole diagonal, written into CVODE's matrix once, when it is created
 * (create_linear_solver).  jac_to_m[k] is where J's k-th nonzero sits among M's (NULL: M's
 * pattern is J's); diag[j] is where M(j, j) sits. */
typedef struct fbg_newton_layout {
    int nnz;
    int *colptr, *rowind;   /* M's pattern (n + 1 and nnz) */
    int *jac_to_m;          /* J's nnz positions in M, or NULL */
    int *diag;              /* n */
} fbg_newton_layout;

static void free_newton_layout(fbg_newton_layout *nl)
{
    if (nl == NULL)
        return;
    free(nl->colptr);
    free(nl->rowind);
    free(nl->jac_to_m);
    free(nl->diag);
    free(nl);
}

/* CVODE's linear-system callback for the sparse solvers: M = I - gamma J written straight into
 * the matrix's values from the kept Jacobian (run->jx, evaluated again when CVODE says jok is
 * false).  CVODE's own path (jac, then SUNMatCopy into a saved J, SUNMatZero, SUNMatScaleAddI,
 * which searches each column for its diagonal) cost about 10 us per setup on the 3-D finger;
 * this is one pass over M's nonzeros. */
static int fbg_cvode_linsys(sunrealtype t, N_Vector y, N_Vector fy, SUNMatrix A, sunbooleantype jok,
                            sunbooleantype *jcur, sunrealtype gamma, void *user_data, N_Vector tmp1,
                            N_Vector tmp2, N_Vector tmp3)
{
    fbg_run *run = (fbg_run *)user_data;
    const fbg_newton_layout *nl = run->newton;
    double *data = SUNSparseMatrix_Data(A);
    const double *jx = run->jx;
    int n = run->model->n_states, nnz = run->model->jac_nnz, j, k, rc;
    (void)fy; (void)tmp1; (void)tmp2; (void)tmp3;
    *jcur = SUNFALSE;
    if (!jok) {
        if ((rc = evaluate_jacobian_values(run, t, y)) != 0)
            return rc;
        *jcur = SUNTRUE;
    }
    if (nl->jac_to_m == NULL) {
        for (k = 0; k < nnz; k++)
            data[k] = -gamma * jx[k];
    } else {
        memset(data, 0, (size_t)nl->nnz * sizeof(double));
        for (k = 0; k < nnz; k++)
            data[nl->jac_to_m[k]] = -gamma * jx[k];
    }
    for (j = 0; j < n; j++)
        data[nl->diag[j]] += 1.0;
    return 0;
}

/* CVODE root callback: the switching surfaces with the current modes. */
static int fbg_cvode_roots(sunrealtype t, N_Vector y, sunrealtype *g, void *user_data)
{
    fbg_run *run = (fbg_run *)user_data;
    inputs_at(run, t);
    return run->model->roots(t, N_VGetArrayPointer(y), run->params, g);
}

/* Store one event (if there is room) and count it. */
static void record_event(fbg_stats *st, const fbg_options *o, double t, int code)
{
    if (o->event_times != NULL && o->event_surfaces != NULL && st->n_events < o->max_events) {
        o->event_times[st->n_events] = t;
        o->event_surfaces[st->n_events] = code;
    }
    st->n_events++;
}

/* At a point where surface k is (numerically) zero (a switch, or the start on a surface), the
 * mode must be the side the trajectory actually moves to: mode 1 needs g > 0 after a probe with
 * mode 1's dynamics, mode 0 needs g <= 0 after a probe with mode 0's.  Each candidate is tried
 * with two explicit Euler probe steps: two, so that a state at rest, whose g moves only through
 * the acceleration (a node resting on a bone surface and pressed onto it), is judged by that
 * acceleration.  The test is the side g ends on, not only the way it moves: the state may sit a
 * hair (|g| <= 1e-14) off the surface while moving along it (a string dragged at zero tension),
 * and a mode that disagrees with the sign of g there is never corrected, because CVODE reports
 * only later sign changes of g (issue 13, item 3: a tendon whose spring stayed slack while its
 * stretch grew).  On the surface itself (g = 0) both tests are the same.
 * The Python reference (reference.py, _settle) makes the same probe.  Returns 0 when a
 * consistent mode was set, 1 when neither side is consistent (a sliding mode: the law would
 * chatter), < 0 when the model could not be evaluated. */
int fbg_settle_mode(const fbg_model *m, double *p, int k, double t, const double *x, double *probe_x,
                    double *probe_f, double *g_probe)
{
    double *mode = p + m->n_params + k;
    double h = 1e-7 * fmax(1.0, fabs(t)), original = *mode, g_after[2];
    int n = m->n_states, j, side, rc;

    for (side = 0; side < 2; side++) {
        *mode = (double)side;
        if ((rc = m->rhs(t, x, p, probe_f)) != 0)
            return rc < 0 ? rc : -1;
        for (j = 0; j < n; j++)
            probe_x[j] = x[j] + h * probe_f[j];
        if ((rc = m->rhs(t + h, probe_x, p, probe_f)) != 0)
            return rc < 0 ? rc : -1;
        for (j = 0; j < n; j++)
            probe_x[j] += h * probe_f[j];
        if ((rc = m->roots(t + 2.0 * h, probe_x, p, g_probe)) != 0)
            return rc < 0 ? rc : -1;
        g_after[side] = g_probe[k];
    }
    if (g_after[1] > 0.0) {
        *mode = 1.0; /* ends on the positive side (if both are consistent: keep the positive one) */
        return 0;
    }
    if (g_after[0] <= 0.0) {
        *mode = 0.0;
        return 0;
    }
    *mode = original;
    return 1;
}

/* Settle every surface that is (numerically) zero at (t, x); records the mode changes as events
 * if `record` (at a root return the caller records the net changes itself). */
static int settle_modes(fbg_run *run, fbg_stats *st, const fbg_options *o, double t, const double *x,
                        const int *on_surface, double *work, int record)
{
    const fbg_model *m = run->model;
    int n = m->n_states, nm = m->n_modes, k, rc;
    double *probe_x = work, *probe_f = work + n, *g_probe = work + 2 * n;

    for (k = 0; k < nm; k++) {
        double before;
        if (!on_surface[k])
            continue;
        before = run->pbuf[m->n_params + k];
        rc = fbg_settle_mode(run->model, run->pbuf, k, t, x, probe_x, probe_f, g_probe);
        if (rc < 0)
            return rc;
        if (rc == 1) {
            set_flag(st, FBG_ERR_CHATTER, "FBG_ERR_CHATTER");
            st->t_solver = t;
            st->last_surface = k;
            set_message(st, "sliding on switching surface %d at t = %.15g: neither side of the switch is "
                        "consistent, so the law chatters (a stuck Coulomb friction, say); smooth this law "
                        "(argument smooth = width) or model the stick phase", k, t);
            return 1;
        }
        if (record && run->pbuf[m->n_params + k] != before)
            record_event(st, o, t, run->pbuf[m->n_params + k] > 0.0 ? k : -k - 1);
    }
    return 0;
}

int fbg_linear_solve(int n, double *A, double *b)
{
    int i, j, k, pivot;
    for (k = 0; k < n; k++) {
        double best = fabs(A[k * n + k]), factor, tmp;
        pivot = k;
        for (i = k + 1; i < n; i++)
            if (fabs(A[i * n + k]) > best) {
                best = fabs(A[i * n + k]);
                pivot = i;
            }
        if (!(best > 0.0) || !isfinite(best))
            return 1;
        if (pivot != k) {
            for (j = 0; j < n; j++) {
                tmp = A[k * n + j];
                A[k * n + j] = A[pivot * n + j];
                A[pivot * n + j] = tmp;
            }
            tmp = b[k];
            b[k] = b[pivot];
            b[pivot] = tmp;
        }
        for (i = k + 1; i < n; i++) {
            factor = A[i * n + k] / A[k * n + k];
            for (j = k; j < n; j++)
                A[i * n + j] -= factor * A[k * n + j];
            b[i] -= factor * b[k];
        }
    }
    for (i = n - 1; i >= 0; i--) {
        double sum = b[i];
        for (j = i + 1; j < n; j++)
            sum -= A[i * n + j] * b[j];
        b[i] = sum / A[i * n + i];
        if (!isfinite(b[i]))
            return 1;
    }
    return 0;
}

/* KLU across CVodeReInit.  CVODE initialises its linear solver again after every restart (every
 * switching event), and SUNDIALS' KLU answers by analysing the matrix afresh (ordering, block
 * triangular form) before it factors.  The pattern is the model's fixed Jacobian pattern, so that
 * analysis is the same every time: these two operations keep it.  The first setup after a restart
 * still factors from scratch (new pivots) -- the same numbers as before, without the analysis.
 * A restart is marked by a kept symbolic analysis and no numeric factorisation.  0 is success
 * (SUNLS_SUCCESS in SUNDIALS 6, SUN_SUCCESS in 7). */
static int fbg_klu_initialize(SUNLinearSolver S)
{
    SUNLinearSolverContent_KLU klu = (SUNLinearSolverContent_KLU)S->content;
    if (klu->symbolic == NULL)
        return SUNLinSolInitialize_KLU(S); /* the very first time: analyse */
    if (klu->numeric != NULL)
        sun_klu_free_numeric(&klu->numeric, &klu->common);
    klu->first_factorize = 0;
    klu->last_flag = 0;
    return 0;
}

static int fbg_klu_setup(SUNLinearSolver S, SUNMatrix A)
{
    SUNLinearSolverContent_KLU klu = (SUNLinearSolverContent_KLU)S->content;
    if (klu->symbolic != NULL && klu->numeric == NULL && !klu->first_factorize) {
        klu->numeric = sun_klu_factor((sunindextype *)SUNSparseMatrix_IndexPointers(A),
                                      (sunindextype *)SUNSparseMatrix_IndexValues(A),
                                      SUNSparseMatrix_Data(A), klu->symbolic, &klu->common);
        if (klu->numeric != NULL) {
            klu->last_flag = 0;
            return 0;
        }
        klu->first_factorize = 1; /* failed (e.g. singular): SUNDIALS' own path reports it */
    }
    return SUNLinSolSetup_KLU(S, A);
}

/* ------------------------------------------------------------------ */
/* Generated sparse LU (FBG_LINSOL_LU)                                  */
/* ------------------------------------------------------------------ */

/* A SUNLinearSolver (direct, on CVODE's CSC matrix of M = I - gamma J in the pattern of
 * model->lu) whose setup runs the model's generated factorisation (fingerbg_compiler/sparselu.py:
 * the ordering, the fill-in and every operation fixed at compile time, the pivots on the diagonal)
 * and whose solve runs the generated triangular solves.  When a static pivot fails the generated
 * code's test (|u_jj| >= FBG_LU_PIVOT_TOLERANCE max |column below it|, and finite, nonzero) that
 * setup, and the solves until the next one, go to a KLU solver on the same matrix (with its own
 * partial pivoting; analysed on first use, the analysis kept as for FBG_LINSOL_KLU), and
 * `fallbacks` counts it.  Each setup tries the generated factorisation first.
 *
 * The tolerance.  The test is threshold partial pivoting's (KLU's, whose default is 1e-3), and it
 * bounds every multiplier of L by 1/tol, so that each elimination step adds at most about
 * eps/tol to the factors' relative backward error.  KLU's 1e-3 sent 573 of the planar finger's
 * 765 setups (scenario 1) to KLU: M = I - gamma J of a mechanism has a unit diagonal where J has
 * none (dq/dt = p/m) next to gamma k of a stiff spring.  The factors only serve CVODE's Newton
 * iteration, which measures its own convergence on the residual and already runs on a matrix up
 * to 20 steps and a 30 % change of gamma old; it needs them to a few digits, not to eps.  1e-8
 * keeps the backward error per step below 2.2e-8 and falls back only where that is no longer
 * true (a zero, tiny or non-finite pivot: tests/test_sparselu.py). */
#define FBG_LU_PIVOT_TOLERANCE 1e-8
/* The same code serves SUNDIALS 6 and 7 (their ops tables differ only in the return type's name,
 * SUNErrCode being an int). */
typedef struct fbg_lu_content {
    const fbg_sparse_lu *lu;
    double *values;          /* the factors, lu->lu_nnz */
    SUNLinearSolver klu;     /* the fallback */
    int klu_ready;           /* klu initialised (its analysis made on first use) */
    int use_klu;             /* the last setup fell back: solve with klu */
    long fallbacks;
    int last_flag;
} fbg_lu_content;

static SUNLinearSolver_Type fbg_lu_gettype(SUNLinearSolver S)
{
    (void)S;
    return SUNLINEARSOLVER_DIRECT;
}

static SUNLinearSolver_ID fbg_lu_getid(SUNLinearSolver S)
{
    (void)S;
    return SUNLINEARSOLVER_CUSTOM;
}

static int fbg_lu_initialize(SUNLinearSolver S)
{
    fbg_lu_content *c = (fbg_lu_content *)S->content;
    c->use_klu = 0;
    c->last_flag = 0;
    return c->klu_ready ? SUNLinSolInitialize(c->klu) : 0; /* (KLU keeps its analysis: fbg_klu_initialize) */
}

static int fbg_lu_setup(SUNLinearSolver S, SUNMatrix A)
{
    fbg_lu_content *c = (fbg_lu_content *)S->content;
    const fbg_sparse_lu *lu = c->lu;
    int rc;
    /* The pattern is model->lu's as long as CVODE kept it (its I - gamma J works in place when the
     * diagonal is there); anything else goes to KLU, which reads the pattern it is given. */
    if (SUNSparseMatrix_IndexPointers(A)[SUNSparseMatrix_Columns(A)] == (sunindextype)lu->m_nnz &&
        lu->factor(SUNSparseMatrix_Data(A), c->values, FBG_LU_PIVOT_TOLERANCE) < 0) {
        c->use_klu = 0;
        return c->last_flag = 0;
    }
    c->fallbacks++;
    c->use_klu = 1;
    if (!c->klu_ready) {
        if ((rc = SUNLinSolInitialize(c->klu)) != 0)
            return c->last_flag = rc;
        c->klu_ready = 1;
    }
    return c->last_flag = SUNLinSolSetup(c->klu, A);
}

static int fbg_lu_solve(SUNLinearSolver S, SUNMatrix A, N_Vector x, N_Vector b, sunrealtype tol)
{
    fbg_lu_content *c = (fbg_lu_content *)S->content;
    int n = c->lu != NULL ? (int)N_VGetLength(x) : 0, i;
    double *xd;
    if (c->use_klu)
        return c->last_flag = SUNLinSolSolve(c->klu, A, x, b, tol);
    N_VScale(1.0, b, x);
    xd = N_VGetArrayPointer(x);
    c->lu->solve(c->values, xd);
    for (i = 0; i < n; i++)
        if (!isfinite(xd[i]))
            return c->last_flag = SUNLS_PACKAGE_FAIL_REC; /* recoverable: CVODE retries */
    return c->last_flag = 0;
}

static sunindextype fbg_lu_lastflag(SUNLinearSolver S)
{
    return (sunindextype)((fbg_lu_content *)S->content)->last_flag;
}

static int fbg_lu_free(SUNLinearSolver S)
{
    if (S == NULL)
        return 0;
    if (S->content != NULL) {
        fbg_lu_content *c = (fbg_lu_content *)S->content;
        if (c->klu != NULL)
            SUNLinSolFree(c->klu);
        free(c->values);
        free(c);
        S->content = NULL;
    }
    SUNLinSolFreeEmpty(S);
    return 0;
}

/* SUNDIALS' KLU with our ordering and kept analysis (below). */
static SUNLinearSolver create_klu(N_Vector y, SUNMatrix A, SUNContext ctx);

/* The generated LU's solver on the CSC matrix A (m_nnz entries), or NULL. */
static SUNLinearSolver create_generated_lu(const fbg_model *m, N_Vector y, SUNMatrix A, SUNContext ctx)
{
    SUNLinearSolver S = SUNLinSolNewEmpty(ctx);
    fbg_lu_content *c;
    if (S == NULL)
        return NULL;
    S->ops->gettype = fbg_lu_gettype;
    S->ops->getid = fbg_lu_getid;
    S->ops->initialize = fbg_lu_initialize;
    S->ops->setup = fbg_lu_setup;
    S->ops->solve = fbg_lu_solve;
    S->ops->lastflag = fbg_lu_lastflag;
    S->ops->free = fbg_lu_free;
    S->content = c = (fbg_lu_content *)calloc(1, sizeof *c);
    if (c == NULL) {
        SUNLinSolFreeEmpty(S);
        return NULL;
    }
    c->lu = &m->lu;
    c->values = (double *)malloc((size_t)(m->lu.lu_nnz > 0 ? m->lu.lu_nnz : 1) * sizeof(double));
    c->klu = create_klu(y, A, ctx);
    if (c->values == NULL || c->klu == NULL) {
        fbg_lu_free(S);
        return NULL;
    }
    return S;
}

/* The fallbacks counted by a generated LU's solver since the last call (0 for any other). */
static long take_lu_fallbacks(SUNLinearSolver S)
{
    long k;
    if (S == NULL || S->ops->setup != fbg_lu_setup)
        return 0;
    k = ((fbg_lu_content *)S->content)->fallbacks;
    ((fbg_lu_content *)S->content)->fallbacks = 0;
    return k;
}

static SUNLinearSolver create_klu(N_Vector y, SUNMatrix A, SUNContext ctx)
{
    SUNLinearSolver LS = SUNLinSol_KLU(y, A, ctx);
    /* AMD (on A + A^T) rather than SUNDIALS' default COLAMD: mechanical Jacobians are nearly
     * structurally symmetric, and with AMD each step cost 13-17 % less on the fingers
     * (3-D: 49.7 against 56.9 us per step) and 10-15 % less on the 3-D chains of 82-642
     * states (the refactorisation fills in less). */
    if (LS != NULL && SUNLinSol_KLUSetOrdering(LS, 0) != 0) {
        SUNLinSolFree(LS);
        LS = NULL;
    }
    if (LS != NULL) {
        LS->ops->initialize = fbg_klu_initialize;
        LS->ops->setup = fbg_klu_setup;
    }
    return LS;
}

/* Where M(j, j) sits in column j of a CSC pattern, or -1. */
static int diagonal_position(const int *colptr, const int *rowind, int j)
{
    int k;
    for (k = colptr[j]; k < colptr[j + 1]; k++)
        if (rowind[k] == j)
            return k;
    return -1;
}

/* M's pattern for KLU: J's, with the diagonal entries J lacks inserted in row order (a
 * mechanism's dq/dt = p/m has none on its q rows). */
static int merge_diagonal(const fbg_model *m, fbg_newton_layout *nl)
{
    int n = m->n_states, j, k, p = 0, placed;
    nl->jac_to_m = (int *)malloc((size_t)(m->jac_nnz > 0 ? m->jac_nnz : 1) * sizeof(int));
    if (nl->jac_to_m == NULL)
        return 1;
    for (j = 0; j < n; j++) {
        nl->colptr[j] = p;
        placed = diagonal_position(m->jac_colptr, m->jac_rowind, j) >= 0;
        for (k = m->jac_colptr[j]; k < m->jac_colptr[j + 1]; k++) {
            if (!placed && m->jac_rowind[k] > j) {
                nl->rowind[p++] = j;
                placed = 1;
            }
            nl->jac_to_m[k] = p;
            nl->rowind[p++] = m->jac_rowind[k];
        }
        if (!placed)
            nl->rowind[p++] = j;
    }
    nl->colptr[n] = p;
    return 0;
}

/* The layout of M = I - gamma J for the sparse solvers: the generated LU's pattern (model->lu)
 * or, for KLU, J's with the whole diagonal.  NULL if out of memory or if the generated pattern
 * lacks a diagonal entry (it never should: sparselu.py puts the whole diagonal in). */
static fbg_newton_layout *newton_layout(const fbg_model *m, int linear_solver)
{
    int n = m->n_states, j, missing = 0, bad = 0;
    const fbg_sparse_lu *lu = &m->lu;
    fbg_newton_layout *nl = (fbg_newton_layout *)calloc(1, sizeof *nl);
    if (nl == NULL)
        return NULL;
    for (j = 0; j < n; j++)
        missing += diagonal_position(m->jac_colptr, m->jac_rowind, j) < 0;
    nl->nnz = linear_solver == FBG_LINSOL_LU ? lu->m_nnz : m->jac_nnz + missing;
    nl->colptr = (int *)malloc((size_t)(n + 1) * sizeof(int));
    nl->rowind = (int *)malloc((size_t)(nl->nnz > 0 ? nl->nnz : 1) * sizeof(int));
    nl->diag = (int *)malloc((size_t)(n > 0 ? n : 1) * sizeof(int));
    if (nl->colptr == NULL || nl->rowind == NULL || nl->diag == NULL)
        bad = 1;
    else if (linear_solver == FBG_LINSOL_LU) {
        memcpy(nl->colptr, lu->m_colptr, (size_t)(n + 1) * sizeof(int));
        memcpy(nl->rowind, lu->m_rowind, (size_t)nl->nnz * sizeof(int));
        if (lu->jac_to_m != NULL && (nl->jac_to_m = (int *)malloc((size_t)m->jac_nnz * sizeof(int))) == NULL)
            bad = 1;
        else if (lu->jac_to_m != NULL)
            memcpy(nl->jac_to_m, lu->jac_to_m, (size_t)m->jac_nnz * sizeof(int));
    } else if (missing == 0) {
        memcpy(nl->colptr, m->jac_colptr, (size_t)(n + 1) * sizeof(int));
        memcpy(nl->rowind, m->jac_rowind, (size_t)nl->nnz * sizeof(int));
    } else
        bad = merge_diagonal(m, nl);
    for (j = 0; !bad && j < n; j++)
        bad = (nl->diag[j] = diagonal_position(nl->colptr, nl->rowind, j)) < 0;
    if (bad) {
        free_newton_layout(nl);
        return NULL;
    }
    return nl;
}

/* The sparse matrix of M in the layout's pattern, which stays: fbg_cvode_linsys writes only
 * its values. */
static SUNMatrix newton_matrix(const fbg_newton_layout *nl, sunindextype n, SUNContext ctx)
{
    SUNMatrix A = SUNSparseMatrix(n, n, (sunindextype)(nl->nnz > 0 ? nl->nnz : 1), CSC_MAT, ctx);
    sunindextype *colptr, *rowind;
    int k;
    if (A == NULL)
        return NULL;
    colptr = SUNSparseMatrix_IndexPointers(A);
    rowind = SUNSparseMatrix_IndexValues(A);
    for (k = 0; k <= (int)n; k++)
        colptr[k] = (sunindextype)nl->colptr[k];
    for (k = 0; k < nl->nnz; k++)
        rowind[k] = (sunindextype)nl->rowind[k];
    memset(SUNSparseMatrix_Data(A), 0, (size_t)nl->nnz * sizeof(double));
    return A;
}

/* The matrix and linear solver of run->linear_solver, the buffer of Jacobian nonzeros (run->jx)
 * and, for the sparse solvers, M's layout (run->newton).  Returns 0, or 1 if something could not
 * be allocated; whatever was created is left in *A / *LS / run->jx / run->newton for the caller
 * to free. */
static int create_linear_solver(fbg_run *run, N_Vector y, SUNContext ctx, SUNMatrix *A, SUNLinearSolver *LS)
{
    const fbg_model *m = run->model;
    sunindextype n = (sunindextype)m->n_states;
    if (run->linear_solver == FBG_LINSOL_LU || run->linear_solver == FBG_LINSOL_KLU) {
        if ((run->newton = newton_layout(m, run->linear_solver)) == NULL)
            return 1;
        *A = newton_matrix(run->newton, n, ctx);
        *LS = *A == NULL ? NULL
              : run->linear_solver == FBG_LINSOL_LU ? create_generated_lu(m, y, *A, ctx) : create_klu(y, *A, ctx);
    } else if (run->linear_solver == FBG_LINSOL_BAND) {
        /* SUNBandMatrix itself keeps the extra upper diagonals the LU factors fill in. */
        *A = SUNBandMatrix(n, (sunindextype)run->band_upper, (sunindextype)run->band_lower, ctx);
        *LS = *A != NULL ? SUNLinSol_Band(y, *A, ctx) : NULL;
    } else {
        *A = SUNDenseMatrix(n, n, ctx);
        *LS = *A != NULL ? SUNLinSol_Dense(y, *A, ctx) : NULL;
    }
    if (run->linear_solver != FBG_LINSOL_DENSE_FD) {
        run->jx = (double *)malloc((size_t)(m->jac_nnz > 0 ? m->jac_nnz : 1) * sizeof(double));
        if (run->jx == NULL)
            return 1;
    }
    return *A == NULL || *LS == NULL;
}

/* Half-bandwidths of the analytic Jacobian's CSC pattern (checked by validate_inputs):
 * entry (i, j) is stored only for -lower <= j - i <= upper.  -1 and -1 without a Jacobian. */
static void jacobian_bandwidths(const fbg_model *m, int *upper, int *lower)
{
    int j, k;
    *upper = *lower = -1;
    if (m->jacobian == NULL)
        return;
    *upper = *lower = 0;
    for (j = 0; j < m->n_states; j++)
        for (k = m->jac_colptr[j]; k < m->jac_colptr[j + 1]; k++) {
            int i = m->jac_rowind[k];
            if (j - i > *upper)
                *upper = j - i;
            if (i - j > *lower)
                *lower = i - j;
        }
}

/* The solver to use: the caller's choice, or by size, density and bandwidth:
 *
 *   n < 12 states                          dense (all three within ~15% of each other)
 *   n >= 25 and nnz <= 0.5 n^2             KLU (the generated LU if there is one, below)
 *   upper + lower <= n / 2                 band
 *   n >= 17 and nnz <= 0.5 n^2             KLU (the same)
 *   otherwise                              dense
 *
 * Measured with bench/band.py (bench/results/band.md; CPU time of whole simulations) on
 * mass-spring chains (10-400 states, 3 nonzeros a column) and stiff reaction-diffusion lines
 * (13-201 states, full bands of half-bandwidth 1-16).  Wherever this rule picks band it beat
 * dense, the previous choice there: 1.2-1.4x at 13-20 states, 1.3-1.6x at 25-33, 1.7-1.9x at 49
 * and 101 states with 30% dense bands; band was never slower than dense, down to a tie at full
 * bandwidth, and its lead grows with n / (upper + lower).  On narrow bands KLU was 15-30% slower
 * than band at 13 states, even at 17-25, up to 13% faster from 33 on; it was faster on wide bands
 * (1.5x at 201 states, half-bandwidth 16) and on sparse unbanded patterns (planar-link chains:
 * 6x at 143 states).  The same runs showed KLU ahead of dense from ~17 states up to ~55% density
 * (a 35-state planar chain: 9.9 ms against 22.8 ms dense), so KLU is taken from 25 states
 * (where it has caught up with band) and densities up to one half, and from 17 states where the
 * pattern is not a narrow band (the 3-D chain of bench/chain.py with one body, 22 states and 45%
 * dense: KLU 10.7 ms against 20.1 ms dense, bench/results/bench.md). */
static int choose_linear_solver(const fbg_model *m, int requested, int upper, int lower)
{
    int n = m->n_states;
    /* Where KLU would be taken, the generated sparse LU if the model has one (KLU stays its
     * fallback on a failing pivot); bench/genlu.py (bench/results/genlu*.md), CPU time per step,
     * solvers taking turns, median of 3 on a machine loaded ~15: straight-line LU against KLU
     * 0.85x on tendon_over_hooks (18 states, 82 operations) and 0.84x on the chain N=1 (22 states,
     * 593); the column kernel 0.77x on the chain N=4 (82 states, 8,776 operations), 0.95x on the
     * chain N=16 (34,372), 0.93x on the planar finger (8,090) and 0.81x on the 3-D finger (44,656;
     * scenario 1), no fallback on any (a second run of the fingers, 5 rounds: 0.91x and 0.94x by
     * the fastest round, 0.63x and 1.07x by the median).  The op list before it ran 0.99-1.10x.
     * Below 12 states, where dense is taken, the straight-line LU was within the noise of dense. */
    int sparse = m->lu.factor != NULL ? FBG_LINSOL_LU : FBG_LINSOL_KLU;
    if (m->jacobian == NULL)
        return FBG_LINSOL_DENSE_FD; /* (band without a Jacobian is refused by validate_inputs) */
    if (requested != FBG_LINSOL_AUTO)
        return requested;
    if (n < 12)
        return FBG_LINSOL_DENSE;
    if (n >= 25 && (double)m->jac_nnz <= 0.5 * (double)n * (double)n)
        return sparse;
    if (2 * (upper + lower) <= n)
        return FBG_LINSOL_BAND;
    if (n >= 17 && (double)m->jac_nnz <= 0.5 * (double)n * (double)n)
        return sparse;
    return FBG_LINSOL_DENSE;
}

static void capture_error(fbg_run *run, const char *function, const char *msg)
{
    snprintf(run->cv_msg, sizeof run->cv_msg, "%s: %s",
             function != NULL ? function : "CVODE",
             msg != NULL ? msg : "(no message)");
    run->have_cv_msg = 1;
}

#if SUNDIALS_VERSION_MAJOR >= 7
/* SUNDIALS 7: context-level error handler (errors only; warnings go to the
 * logger). */
static void fbg_err_handler(int line, const char *func, const char *file,
                            const char *msg, SUNErrCode err_code,
                            void *err_user_data, SUNContext sunctx)
{
    (void)line;
    (void)file;
    (void)err_code;
    (void)sunctx;
    capture_error((fbg_run *)err_user_data, func, msg);
}
#else
/* SUNDIALS 6: CVODE-level error handler.  It also receives warnings
 * (error_code == CV_WARNING > 0); those are not failures and must not
 * overwrite the message of a real error, so they are dropped.  Installing
 * the handler also keeps CVODE from printing to stderr. */
static void fbg_err_handler(int error_code, const char *module,
                            const char *function, char *msg, void *user_data)
{
    (void)module;
    if (error_code >= 0)
        return;
    capture_error((fbg_run *)user_data, function, msg);
}
#endif

/* ------------------------------------------------------------------ */
/* Input validation                                                     */
/* ------------------------------------------------------------------ */

#define FBG_BAD(...)                     \
    do {                                 \
        set_message(st, __VA_ARGS__);    \
        return FBG_ERR_BAD_INPUT;        \
    } while (0)

static int validate_inputs(const fbg_model *model, const double *params,
                           const double *x0, double t0, const double *t_out,
                           int n_out, const fbg_options *opt,
                           const double *x_out, const double *y_out,
                           fbg_stats *st)
{
    int i, n;

    if (model == NULL)
        FBG_BAD("model is NULL");
    n = model->n_states;
    if (n < 0)
        FBG_BAD("model->n_states = %d is negative", n);
    if (model->n_params < 0)
        FBG_BAD("model->n_params = %d is negative", model->n_params);
    if (model->n_inputs < 0 || model->n_inputs > model->n_params)
        FBG_BAD("model->n_inputs = %d is not within 0..n_params = %d", model->n_inputs, model->n_params);
    if (model->n_outputs < 0)
        FBG_BAD("model->n_outputs = %d is negative", model->n_outputs);
    if (n > 0 && model->rhs == NULL)
        FBG_BAD("model->rhs is NULL (model has %d states)", n);
    if (model->n_outputs > 0 && model->outputs == NULL)
        FBG_BAD("model->outputs is NULL but model->n_outputs = %d",
                model->n_outputs);

    if (model->n_params > 0 && params == NULL)
        FBG_BAD("params is NULL but model->n_params = %d", model->n_params);
    for (i = 0; i < model->n_params; i++)
        if (!isfinite(params[i]))
            FBG_BAD("params[%d] = %g is not finite", i, params[i]);

    if (!isfinite(t0))
        FBG_BAD("t0 = %g is not finite", t0);
    if (n > 0 && x0 == NULL)
        FBG_BAD("x0 is NULL but model->n_states = %d", n);
    for (i = 0; i < n; i++)
        if (!isfinite(x0[i]))
            FBG_BAD("x0[%d] = %g is not finite", i, x0[i]);

    if (n_out < 0)
        FBG_BAD("n_out = %d is negative", n_out);
    if (n_out > 0 && t_out == NULL)
        FBG_BAD("t_out is NULL but n_out = %d", n_out);
    for (i = 0; i < n_out; i++) {
        if (!isfinite(t_out[i]))
            FBG_BAD("t_out[%d] = %g is not finite", i, t_out[i]);
        if (i == 0 && t_out[0] < t0)
            FBG_BAD("t_out[0] = %.17g is before t0 = %.17g", t_out[0], t0);
        if (i > 0 && t_out[i] < t_out[i - 1])
            FBG_BAD("t_out[%d] = %.17g is less than t_out[%d] = %.17g "
                    "(t_out must be non-decreasing)",
                    i, t_out[i], i - 1, t_out[i - 1]);
    }
    if (n_out > 0 && n > 0 && x_out == NULL)
        FBG_BAD("x_out is NULL but %d rows of %d states are requested",
                n_out, n);
    if (n_out > 0 && model->n_outputs > 0 && y_out == NULL)
        FBG_BAD("y_out is NULL but %d rows of %d outputs are requested",
                n_out, model->n_outputs);

    if (opt == NULL)
        FBG_BAD("options is NULL");
    if (!isfinite(opt->rtol) || opt->rtol < 0.0)
        FBG_BAD("options->rtol = %g must be finite and >= 0", opt->rtol);
    if (opt->n_atol != 1 && opt->n_atol != n)
        FBG_BAD("options->n_atol = %d must be 1 (scalar) or n_states = %d",
                opt->n_atol, n);
    if (opt->n_atol > 0 && opt->atol == NULL)
        FBG_BAD("options->atol is NULL but options->n_atol = %d", opt->n_atol);
    for (i = 0; i < opt->n_atol; i++) {
        if (!isfinite(opt->atol[i]) || opt->atol[i] < 0.0)
            FBG_BAD("options->atol[%d] = %g must be finite and >= 0",
                    i, opt->atol[i]);
        /* With rtol == 0 the error weight is 1/atol: a zero atol would make
         * CVODE fail later with a much less specific message. */
        if (n > 0 && opt->rtol == 0.0 && opt->atol[i] == 0.0)
            FBG_BAD("options->atol[%d] = 0 together with options->rtol = 0 "
                    "gives an infinite error weight", i);
    }
    if (!isfinite(opt->h_init) || opt->h_init < 0.0)
        FBG_BAD("options->h_init = %g must be finite and >= 0 (0 = automatic)",
                opt->h_init);
    if (!isfinite(opt->h_max) || opt->h_max < 0.0)
        FBG_BAD("options->h_max = %g must be finite and >= 0 (0 = unlimited)",
                opt->h_max);
    if (opt->linear_solver == FBG_LINSOL_LU && n > 0 && (model->jacobian == NULL || model->lu.factor == NULL))
        FBG_BAD("options->linear_solver = FBG_LINSOL_LU needs the model's generated sparse LU, and this "
                "model has none (%s; use FBG_LINSOL_KLU or FBG_LINSOL_AUTO)",
                model->jacobian == NULL ? "no analytic Jacobian" : "its factorisation would be too large");
    if (model->lu.factor != NULL && (model->lu.solve == NULL || model->lu.m_colptr == NULL ||
                                     model->lu.m_rowind == NULL || model->lu.m_colptr[n] != model->lu.m_nnz ||
                                     model->lu.lu_nnz < model->lu.m_nnz))
        FBG_BAD("model->lu is set but inconsistent (its solve function or M's pattern is missing)");
    if (opt->linear_solver < FBG_LINSOL_AUTO || opt->linear_solver > FBG_LINSOL_LU)
        FBG_BAD("options->linear_solver = %d is not one of FBG_LINSOL_*",
                opt->linear_solver);
    if (model->jacobian != NULL) {
        if (model->jac_nnz < 0 || model->jac_colptr == NULL ||
            (model->jac_nnz > 0 && model->jac_rowind == NULL))
            FBG_BAD("model->jacobian is set but its sparsity pattern is missing");
        /* The pattern is scattered into the matrices: it must stay inside n x n. */
        if (model->jac_colptr[0] != 0 || model->jac_colptr[n] != model->jac_nnz)
            FBG_BAD("model->jac_colptr must run from 0 to jac_nnz = %d (it runs from %d to %d)",
                    model->jac_nnz, model->jac_colptr[0], model->jac_colptr[n]);
        for (i = 0; i < n; i++)
            if (model->jac_colptr[i + 1] < model->jac_colptr[i])
                FBG_BAD("model->jac_colptr decreases after column %d", i);
        for (i = 0; i < model->jac_nnz; i++)
            if (model->jac_rowind[i] < 0 || model->jac_rowind[i] >= n)
                FBG_BAD("model->jac_rowind[%d] = %d is not a row index 0..%d", i, model->jac_rowind[i], n - 1);
    } else if (opt->linear_solver == FBG_LINSOL_BAND && n > 0) {
        FBG_BAD("options->linear_solver = FBG_LINSOL_BAND needs the bandwidths of the Jacobian, "
                "which come from the analytic Jacobian's sparsity pattern, and this model has no "
                "analytic Jacobian (use FBG_LINSOL_DENSE_FD or FBG_LINSOL_AUTO)");
    }
    if (model->n_modes < 0 || (model->n_modes > 0 && (model->roots == NULL || model->init_modes == NULL)))
        FBG_BAD("model->n_modes = %d but its root or mode function is missing", model->n_modes);
    if (opt->max_events < 0)
        FBG_BAD("options->max_events = %d is negative", opt->max_events);
    if (opt->progress != NULL && (!isfinite(opt->progress_interval) || opt->progress_interval < 0.0))
        FBG_BAD("options->progress_interval = %g must be finite and >= 0 (0 = at every output time)",
                opt->progress_interval);
    if (opt->max_order < 0 || opt->max_order > 5)
        FBG_BAD("options->max_order = %d must be in 0..5 (0 = default 5)",
                opt->max_order);
    if (!isfinite(opt->delta_gamma_max) || opt->delta_gamma_max < 0.0)
        FBG_BAD("options->delta_gamma_max = %g must be finite and >= 0 (0 = default 0.3)", opt->delta_gamma_max);
    if (opt->lsetup_frequency < 0)
        FBG_BAD("options->lsetup_frequency = %ld must be >= 0 (0 = default 20)", opt->lsetup_frequency);
    if (opt->stability_limit_detection < -1 || opt->stability_limit_detection > 1)
        FBG_BAD("options->stability_limit_detection = %d must be 1 (on), -1 (off) or 0 (default)",
                opt->stability_limit_detection);
    return FBG_OK;
}

#undef FBG_BAD

/* ------------------------------------------------------------------ */
/* Reporting                                                            */
/* ------------------------------------------------------------------ */

/* Statistics are collected whenever CVODE memory exists, also after a
 * failure, because they are what tells a user *why* it failed (e.g. many
 * error-test failures vs. many convergence failures).  CVodeReInit, at every
 * switch, sets CVODE's counters back to zero, so they are added up here:
 * called before each restart and once at the end. */
static void collect_stats(void *mem, fbg_stats *st)
{
    long int v = 0, nfe = 0, nfe_ls = 0;
    int q = 0;
    sunrealtype h = 0.0;

    if (CVodeGetNumSteps(mem, &v) == CV_SUCCESS)
        st->steps += v;
    if (CVodeGetNumRhsEvals(mem, &nfe) != CV_SUCCESS)
        nfe = 0;
    if (CVodeGetNumLinRhsEvals(mem, &nfe_ls) != CVLS_SUCCESS)
        nfe_ls = 0;
    /* The header documents rhs_evals as including the difference-quotient
     * Jacobian evaluations, which CVODE counts separately. */
    st->rhs_evals += nfe + nfe_ls;
    st->lin_rhs_evals += nfe_ls;
    if (CVodeGetNumJacEvals(mem, &v) == CVLS_SUCCESS)
        st->jac_evals += v;
    if (CVodeGetNumErrTestFails(mem, &v) == CV_SUCCESS)
        st->err_test_fails += v;
    if (CVodeGetNumNonlinSolvIters(mem, &v) == CV_SUCCESS)
        st->nonlin_iters += v;
    if (CVodeGetNumNonlinSolvConvFails(mem, &v) == CV_SUCCESS)
        st->nonlin_conv_fails += v;
    if (CVodeGetLastOrder(mem, &q) == CV_SUCCESS)
        st->last_order = q;
    if (CVodeGetLastStep(mem, &h) == CV_SUCCESS)
        st->last_step = h;
    if (CVodeGetNumLinSolvSetups(mem, &v) == CV_SUCCESS)
        st->lin_setups += v;
    if (CVodeGetSensNumRhsEvals(mem, &v) == CV_SUCCESS) /* (CV_NO_SENS without sensitivities) */
        st->sens_rhs_evals += v;
    if (CVodeGetSensNumErrTestFails(mem, &v) == CV_SUCCESS)
        st->sens_err_test_fails += v;
}

/* Build the message for a failed CVode() call towards t_target.  The
 * model-level cause (non-finite derivative, failing RHS) comes first because
 * it is what the user can act on; CVODE's own text and the time reached
 * follow. */
static void report_cvode_failure(fbg_stats *st, const fbg_run *run,
                                 void *mem, int flag, double t_target)
{
    sunrealtype tcur = NAN;
    const char *cvmsg = run->have_cv_msg ? run->cv_msg
                                         : "no message from CVODE";

    set_cvode_flag(st, flag);
    st->rhs_fail_code = run->rhs_fail_count > 0 ? run->rhs_fail_code : 0;
    if (CVodeGetCurrentTime(mem, &tcur) != CV_SUCCESS)
        tcur = NAN;
    st->t_solver = (double)tcur;

    if (run->nonfinite_count > 0)
        set_message(st,
                    "right-hand side produced a non-finite value (NaN or Inf) "
                    "at t = %.17g (xdot[%d] = %g); %s "
                    "[integrating towards t = %.15g, reached t = %.15g]",
                    run->nonfinite_t, run->nonfinite_index,
                    run->nonfinite_value, cvmsg, t_target, (double)tcur);
    else if (run->rhs_fail_count > 0)
        set_message(st,
                    "right-hand side function returned %d at t = %.17g; %s "
                    "[integrating towards t = %.15g, reached t = %.15g]",
                    run->rhs_fail_code, run->rhs_fail_t, cvmsg, t_target,
                    (double)tcur);
    else
        set_message(st,
                    "%s [integrating towards t = %.15g, reached t = %.15g]",
                    cvmsg, t_target, (double)tcur);
}

/* A failing CVODE setup call (CVodeInit, CVodeSetXxx, ...). */
static void report_setup_failure(fbg_stats *st, const fbg_run *run,
                                 const char *call, int flag)
{
    set_cvode_flag(st, flag);
    set_message(st, "%s failed: %s", call,
                run->have_cv_msg ? run->cv_msg : "no message from CVODE");
}

/* CVode refuses an output time within a few roundoffs of t0 (CV_TOO_CLOSE);
 * such a row is, to working precision, the initial state. */
static int is_initial_time(double t, double t0)
{
    return t == t0 ||
           (t - t0) <= 4.0 * DBL_EPSILON * fmax(fabs(t0), fabs(t));
}

/* Outputs of row `row` into y_out (which may be NULL when there are no
 * outputs, so the row pointer is only formed when it is needed). */
static int write_outputs(const fbg_model *model, const double *params,
                         double t, const double *x, double *y_out, int row,
                         fbg_stats *st)
{
    int rc;
    if (model->n_outputs <= 0)
        return FBG_OK;
    rc = model->outputs(t, x, params,
                        y_out + (size_t)row * (size_t)model->n_outputs);
    if (rc != 0) {
        set_flag(st, FBG_ERR_OUTPUTS, "FBG_ERR_OUTPUTS");
        set_message(st, "outputs function returned %d at t_out[%d] = %.15g",
                    rc, row, t);
        return FBG_ERR_OUTPUTS;
    }
    return FBG_OK;
}

/* More than `limit` events in one output interval.  Regular switching (a PWM source faster than
 * the output grid) keeps the time between its events; Zeno-like accumulation (a ball bouncing to
 * rest, a stiff contact) shrinks it towards a point, so the last gap is far below the mean. */
static void report_chatter(fbg_stats *st, const fbg_interval *iv, long limit)
{
    double mean_gap = (iv->last_t - iv->first_t) / (double)(iv->instants > 1 ? iv->instants - 1 : 1);
    int accumulating = iv->last_gap < 1e-3 * mean_gap;

    set_flag(st, FBG_ERR_CHATTER, "FBG_ERR_CHATTER");
    st->t_solver = iv->last_t;
    set_message(st, "more than %ld switching events between the output times t = %.15g and t = %.15g "
                "(the last on surface %d at t = %.15g, %.3g after the one before; %.3g apart on average): %s",
                limit, iv->t_start, iv->t_end, iv->last_surface, iv->last_t, iv->last_gap, mean_gap,
                accumulating ? "the events accumulate towards one time (Zeno-like chattering); smooth this "
                               "law (argument smooth = width) or add damping"
                             : "the switching is regular, only faster than the output times; raise "
                               "max_events_per_interval or choose a smaller dt");
}

/* ------------------------------------------------------------------ */
/* Switching: surfaces of time alone, and the switch at an event        */
/* ------------------------------------------------------------------ */

/* The scan of a surface of time alone samples g ahead of the integrator this fraction of the
 * surface's time scale 1/omega apart (timed_spacing). */
#define FBG_TIMED_FRACTION 0.5
/* At most this many samples per scan: a longer one stops CVODE where it got to and goes on from
 * there (a slow surface over a long interval costs no more than its own time scale asks for). */
#define FBG_TIMED_MAX_SAMPLES 100000L
/* More than this many samples of one surface at the smallest spacing (timed_floor), and more than
 * half of its samples: the surface moves faster than the scan can follow.  It is left to CVODE's own
 * root finding and reported (stats.unresolved_*).  (Right after a crossing of a surface whose
 * curvature does not vanish there, one or two samples at the floor are normal.) */
#define FBG_TIMED_STUCK 1000

/* The smallest sample spacing at time t: far above the roundoff of t, far below any time scale a
 * model of a physical system has. */
static double timed_floor(double t)
{
    return 1e-12 * fmax(1.0, fabs(t));
}

/* The spacing of the samples of one surface of time alone at t, from d = (g, g', g'', g''').
 * omega^2 = max(|g''/g|, |g'''/g'|) is the local frequency: for A sin(w t + phi) both ratios are
 * w^2 everywhere (the first where g != 0, the second where g' != 0), so the samples are at most
 * half a radian of phase apart and two crossings, pi / w apart, cannot fall between two samples.
 * A carrier with an offset, sin(w t) - c (a PWM comparator), has crossings closer than pi / w
 * near its peaks; there |g''/g| = w^2 sin / (sin - c) grows as g approaches zero, and the spacing
 * shrinks with the gap.  A polynomial's spacing is of the order of its distance to its roots. */
static double timed_spacing(const double *d, double t)
{
    double w2 = 0.0;
    if (d[0] == 0.0 && d[1] == 0.0)
        return timed_floor(t); /* on a double root: move off it */
    if (d[0] != 0.0)
        w2 = fabs(d[2] / d[0]);
    if (d[1] != 0.0)
        w2 = fmax(w2, fabs(d[3] / d[1]));
    if (!isfinite(w2))
        return timed_floor(t);
    if (w2 == 0.0)
        return INFINITY; /* no curvature at all: at most one crossing ahead, CVODE finds it */
    return fmax(FBG_TIMED_FRACTION / sqrt(w2), timed_floor(t));
}

/* Does surface k's value g disagree with its frozen mode (mode 1 is g > 0 or g >= 0)? */
static int disagrees(const fbg_run *run, int k, double g)
{
    return run->pbuf[run->model->n_params + k] != 0.0 ? g < 0.0 : g > 0.0;
}

/* Scan the surfaces of time alone from t_from towards t_to for the first sample where one of them
 * disagrees with its mode.  *t_stop is that sample's time (CVODE is stopped there, so that its
 * last step holds one crossing, which its root finding then locates), or t_to, or where a long scan
 * got to.  *due is the surface that already disagrees at t_from (CVODE stopped past a crossing it
 * did not report: the switch is made there), else -1.  Returns 0, or the model function's code. */
static int scan_timed_surfaces(fbg_run *run, fbg_stats *st, double t_from, double t_to,
                               double *t_stop, int *due)
{
    const fbg_model *m = run->model;
    double a = t_from, *d = run->timed_d;
    long samples;
    int j, rc;

    *t_stop = t_to;
    *due = -1;
    for (samples = 0;; samples++) {
        double spacing = INFINITY;
        int narrowest = -1;
        if ((rc = m->timed_derivatives(a, run->pbuf, d)) != 0)
            return rc;
        for (j = 0; j < m->n_timed; j++) {
            int k = m->timed_surfaces[j];
            double step;
            if (run->timed_off[j])
                continue;
            if (disagrees(run, k, d[4 * j])) {
                /* at t_from a value within CVODE's root tolerance of zero is the switch just made */
                if (samples > 0 || fabs(d[4 * j]) > fabs(d[4 * j + 1]) * timed_floor(a)) {
                    if (samples == 0)
                        *due = k;
                    *t_stop = a;
                    return 0;
                }
            }
            step = timed_spacing(d + 4 * j, a);
            if (step < spacing) {
                spacing = step;
                narrowest = j;
            }
        }
        if (a >= t_to)
            return 0;
        if (samples >= FBG_TIMED_MAX_SAMPLES) {
            *t_stop = a;
            return 0;
        }
        if (narrowest >= 0) {
            long *count = run->timed_counts + 2 * narrowest;
            count[0]++;
            count[1] += spacing <= timed_floor(a);
            if (count[1] > FBG_TIMED_STUCK && 2 * count[1] > count[0]) {
                run->timed_off[narrowest] = 1;
                st->unresolved_surface = m->timed_surfaces[narrowest];
                st->unresolved_t = a;
            }
        }
        a = fmin(a + spacing, t_to);
    }
}

/* Before each CVode call of a model with surfaces of time alone: scan from where the integrator is
 * towards the output time ti, and stop CVODE at the scan's stop (*target).  Returns 0; k + 1 when
 * surface k is due where the integrator is (y is then the state there, for the caller to switch);
 * -1 with st->flag set. */
static int advance_timed_stop(fbg_run *run, fbg_stats *st, void *mem, N_Vector y, double ti, double *target)
{
    sunrealtype tn = 0.0;
    double t_stop;
    int due, flag;

    *target = ti;
    if (CVodeGetCurrentTime(mem, &tn) != CV_SUCCESS || (double)tn >= ti)
        return 0; /* (past ti only within a step already taken: CVODE interpolates) */
    if (scan_timed_surfaces(run, st, (double)tn, ti, &t_stop, &due) != 0) {
        set_flag(st, FBG_ERR_OUTPUTS, "FBG_ERR_OUTPUTS");
        set_message(st, "the switching surfaces of time alone could not be evaluated after t = %.15g", (double)tn);
        return -1;
    }
    if (due >= 0) {
        flag = CVodeGetDky(mem, tn, 0, y);
        if (flag < 0) {
            report_setup_failure(st, run, "CVodeGetDky", flag);
            return -1;
        }
        if (run->sens != NULL && sens_fetch(run, st, mem, (double)tn) != 0)
            return -1;
        return due + 1;
    }
    flag = CVodeSetStopTime(mem, t_stop);
    if (flag < 0) {
        report_setup_failure(st, run, "CVodeSetStopTime", flag);
        return -1;
    }
    *target = t_stop;
    return 0;
}

/* A switch at tret: the crossed surfaces (rootsfound[k] = +1 rising, -1 falling) take the side
 * they cross to, every surface the state sits on is settled (the restart must not keep a side the
 * trajectory is about to leave), the net mode changes are recorded as events, and CVODE restarts
 * at tret, so that no step spans the switch.  Returns 0, or 1 with st->flag set. */
static int switch_modes(fbg_run *run, fbg_stats *st, const fbg_options *o, void *mem, double tret,
                        N_Vector y, fbg_interval *interval, long max_interval_events)
{
    const fbg_model *m = run->model;
    double *x = N_VGetArrayPointer(y), *mode = run->pbuf + m->n_params;
    int k, rc, flag;

    inputs_at(run, tret);
    if (m->roots(tret, x, run->pbuf, run->work) != 0) {
        set_flag(st, FBG_ERR_OUTPUTS, "FBG_ERR_OUTPUTS");
        set_message(st, "the switching surfaces could not be evaluated at t = %.15g", tret);
        return 1;
    }
    memcpy(run->modes_before, mode, (size_t)m->n_modes * sizeof(double));
    for (k = 0; k < m->n_modes; k++) {
        /* A surface of time alone goes where its own sign goes, whatever the dynamics: no probe (a
         * probe step could land past its next crossing when it switches fast). */
        run->on_surface[k] = (run->rootsfound[k] != 0 || fabs(run->work[k]) <= 1e-14) && run->timed_slot[k] < 0;
        if (run->rootsfound[k] != 0)
            mode[k] = run->rootsfound[k] > 0 ? 1.0 : 0.0;
    }
    /* The crossing direction gives the new side; check that the dynamics agree. */
    rc = settle_modes(run, st, o, tret, x, run->on_surface, run->work, 0);
    /* The events are the net mode changes: a crossing that settling undoes, or one that only finds
     * again the side a switch an instant before already took (the state a hair past the surface
     * after the restart), changes nothing and is no event; the Python reference records the same. */
    for (k = 0; k < m->n_modes; k++) {
        if (mode[k] == run->modes_before[k])
            continue;
        record_event(st, o, tret, mode[k] > 0.0 ? k : -k - 1);
        if (interval->events++ == 0) {
            interval->first_t = tret;
            interval->instants = 1;
        } else if (tret != interval->last_t) {
            interval->last_gap = tret - interval->last_t;
            interval->instants++;
        }
        interval->last_t = tret;
        interval->last_surface = k;
        st->last_surface = k;
    }
    if (rc != 0) {
        if (rc < 0) {
            set_flag(st, FBG_ERR_OUTPUTS, "FBG_ERR_OUTPUTS");
            set_message(st, "the model could not be evaluated at the switch at t = %.15g", tret);
        }
        return 1;
    }
    if (interval->events > max_interval_events) {
        report_chatter(st, interval, max_interval_events);
        return 1;
    }
    collect_stats(mem, st); /* ReInit zeroes CVODE's counters */
    flag = CVodeReInit(mem, tret, y);
    if (flag < 0) {
        report_setup_failure(st, run, "CVodeReInit", flag);
        return 1;
    }
    if (run->sens != NULL && sens_restart(run, st, mem, tret, x) != 0)
        return 1;
    return 0;
}

/* ------------------------------------------------------------------ */
/* fbg_simulate                                                         */
/* ------------------------------------------------------------------ */

/* The SUNDIALS objects of a simulation.  A workspace (fbg_workspace_new) keeps them from one run to
 * the next: a run of the same model with the same linear solver restarts them (reuse_solver)
 * instead of creating them again, which was most of the runtime's cost of a short run.  A
 * simulation without a workspace has them on its stack and frees them at its end. */
typedef struct fbg_workspace {
    SUNContext ctx;
    N_Vector y, abstol;
    SUNMatrix A;
    SUNLinearSolver LS;
    void *mem;
    double *jx;               /* the Jacobian's nonzeros, run->jx */
    fbg_newton_layout *newton; /* M's layout (sparse paths), run->newton */
    const fbg_model *model;   /* what the objects were made for */
    int linear_solver;
} fbg_solver;

/* Free the objects (the workspace stays, empty). */
static void free_solver(fbg_solver *sv)
{
    if (sv->mem != NULL)
        CVodeFree(&sv->mem);
    if (sv->LS != NULL)
        SUNLinSolFree(sv->LS);
    if (sv->A != NULL)
        SUNMatDestroy(sv->A);
    if (sv->abstol != NULL)
        N_VDestroy(sv->abstol);
    if (sv->y != NULL)
        N_VDestroy(sv->y);
    if (sv->ctx != NULL)
        SUNContext_Free(&sv->ctx);
    free(sv->jx);
    free_newton_layout(sv->newton);
    memset(sv, 0, sizeof *sv);
}

fbg_workspace *fbg_workspace_new(void)
{
    return (fbg_workspace *)calloc(1, sizeof(fbg_workspace));
}

void fbg_workspace_free(fbg_workspace *ws)
{
    if (ws == NULL)
        return;
    free_solver(ws);
    free(ws);
}

static int fail_alloc(fbg_stats *st, const char *what)
{
    set_flag(st, FBG_ERR_ALLOC, "FBG_ERR_ALLOC");
    set_message(st, "%s", what);
    return st->flag;
}

/* ------------------------------------------------------------------ */
/* Forward sensitivities (CVODES)                                       */
/* ------------------------------------------------------------------ */

/* Design (fbg_sensitivity in fbg_runtime.h; fingerbg_compiler/sensitivity.py for the matrices):
 *
 *  - The sensitivity right-hand side is ours (CVodeSensInit with a CVSensRhsFn, all
 *    sensitivities in one call): ds_k/dt = df/dx s_k + df/dp v_k with the generated df/dx and
 *    df/dp, evaluated once per call for every k.  CVODES' own difference quotients would perturb
 *    p itself and could not follow a direction v_k that moves several parameters at once (a
 *    default that reads the parameter).
 *  - CV_STAGGERED by default: the states' Newton iteration converges first, then the
 *    sensitivities' (linear in s) with the same matrix; measured against CV_SIMULTANEOUS in
 *    bench/fit.py (bench/results/fit.md).
 *  - Error control: the sensitivities are in the local error test (CVodeSetSensErrCon) with the
 *    tolerances CVODES derives from the states' (CVodeSensEEtolerances): atol / |pbar_k|, pbar_k
 *    the parameter's magnitude (fbg_sensitivity.scale).
 *  - Switches: the state is continuous but f jumps from f- to f+; the sensitivities take the jump
 *    s+ = s- + (f- - f+) dtau/dtheta of the first surface crossed, with dtau/dtheta =
 *    -(dg/dx s- + dg/dp v) / (dg/dx f- + dg/dt) (the modes before the switch), then CVODES
 *    restarts with them (CVodeSensReInit) after CVodeReInit.  A crossing with dg/dt = 0 along the
 *    trajectory (grazing) has no such jump: the sensitivities go on without it, and it is counted
 *    (stats.sens_grazing).  Several surfaces crossed at the same instant share the first one's
 *    dtau. */
struct fbg_sens_run {
    const fbg_sensitivity *spec;
    int ism;                    /* CV_STAGGERED or CV_SIMULTANEOUS */
    N_Vector *yS;               /* the sensitivities where CVODE is (after each return, and a restart) */
    double *jx, *px, *gy, *gx;  /* nonzeros of df/dx, df/dp, dy/d[x, p], dg/d[x, p, t] */
    double *grow;               /* one row of dg/d[x, p, t] */
    double *fminus, *fplus, *pold;  /* f before and after a switch; p with the modes before it */
};

/* out += A w, A in compressed columns (n_cols columns) */
static void csc_multiply_add(const fbg_derivative *a, const double *values, int first_col, int n_cols,
                             const double *w, double *out)
{
    for (int j = 0; j < n_cols; j++) {
        if (w[j] == 0.0)
            continue;
        for (int k = a->colptr[first_col + j]; k < a->colptr[first_col + j + 1]; k++)
            out[a->rowind[k]] += values[k] * w[j];
    }
}

static int fbg_cvode_sens_rhs(int Ns, sunrealtype t, N_Vector y, N_Vector ydot, N_Vector *yS, N_Vector *ySdot,
                              void *user_data, N_Vector tmp1, N_Vector tmp2)
{
    fbg_run *run = (fbg_run *)user_data;
    const fbg_model *m = run->model;
    struct fbg_sens_run *sr = run->sens;
    const double *x = N_VGetArrayPointer(y);
    fbg_derivative jac = {m->jacobian, m->jac_nnz, m->jac_colptr, m->jac_rowind};
    int n = m->n_states, rc;
    (void)ydot; (void)tmp1; (void)tmp2;

    inputs_at(run, t);
    if ((rc = m->jacobian(t, x, run->params, sr->jx)) != 0 || (rc = m->dfdp.values(t, x, run->params, sr->px)) != 0)
        return rc;
    for (int k = 0; k < Ns; k++) {
        double *out = N_VGetArrayPointer(ySdot[k]);
        memset(out, 0, (size_t)n * sizeof(double));
        csc_multiply_add(&jac, sr->jx, 0, n, N_VGetArrayPointer(yS[k]), out);
        csc_multiply_add(&m->dfdp, sr->px, 0, m->n_params, sr->spec->directions + (size_t)k * m->n_params, out);
        for (int i = 0; i < n; i++)
            if (!isfinite(out[i]))
                return 1; /* recoverable: CVODE retries with a smaller step */
    }
    return 0;
}

static int sens_bad(fbg_stats *st, const char *what)
{
    set_flag(st, FBG_ERR_BAD_INPUT, "FBG_ERR_BAD_INPUT");
    set_message(st, "sensitivities: %s", what);
    return st->flag;
}

static int sens_check(const fbg_model *m, const fbg_sensitivity *s, fbg_stats *st)
{
    if (m->dfdp.values == NULL || m->dx0dp.values == NULL || m->dydxp.values == NULL || m->dgdxpt.values == NULL)
        return sens_bad(st, "this model library was compiled without the derivatives they need "
                            "(fingerbg compile --sensitivities; from Python, simulate(sensitivities=...) builds them)");
    if (m->n_states == 0)
        return sens_bad(st, "the model has no states");
    if (s->n_sens <= 0 || s->directions == NULL || s->s0 == NULL || s->xs_out == NULL
        || (m->n_outputs > 0 && s->ys_out == NULL))
        return sens_bad(st, "n_sens must be positive, with directions, s0, xs_out (and ys_out for the outputs)");
    if (s->method != FBG_SENS_STAGGERED && s->method != FBG_SENS_SIMULTANEOUS)
        return sens_bad(st, "method must be FBG_SENS_STAGGERED or FBG_SENS_SIMULTANEOUS");
    for (size_t i = 0; i < (size_t)s->n_sens * (size_t)m->n_params; i++)
        if (!isfinite(s->directions[i]))
            return sens_bad(st, "a direction is not finite");
    for (size_t i = 0; i < (size_t)s->n_sens * (size_t)m->n_states; i++)
        if (!isfinite(s->s0[i]))
            return sens_bad(st, "an initial sensitivity is not finite");
    return 0;
}

static double *sens_buffer(int count)
{
    return (double *)calloc((size_t)(count > 0 ? count : 1), sizeof(double));
}

/* After prepare_solver: the sensitivities at s0, CVODES told about them. */
static int sens_setup(fbg_run *run, fbg_stats *st, const fbg_sensitivity *spec, void *mem, N_Vector y)
{
    const fbg_model *m = run->model;
    int n = m->n_states, np = m->n_params, ns = spec->n_sens, flag;
    struct fbg_sens_run *sr;
    double *pbar;

    if (sens_check(m, spec, st) != 0)
        return st->flag;
    sr = run->sens = (struct fbg_sens_run *)calloc(1, sizeof *sr);
    if (sr == NULL)
        return fail_alloc(st, "could not allocate the sensitivities");
    sr->spec = spec;
    sr->ism = spec->method == FBG_SENS_SIMULTANEOUS ? CV_SIMULTANEOUS : CV_STAGGERED;
    sr->yS = N_VCloneVectorArray(ns, y);
    sr->jx = sens_buffer(m->jac_nnz);
    sr->px = sens_buffer(m->dfdp.nnz);
    sr->gy = sens_buffer(m->dydxp.nnz);
    sr->gx = sens_buffer(m->dgdxpt.nnz);
    sr->grow = sens_buffer(n + np + 1);
    sr->fminus = sens_buffer(n);
    sr->fplus = sens_buffer(n);
    sr->pold = sens_buffer(np + m->n_modes);
    pbar = sens_buffer(ns);
    if (sr->yS == NULL || sr->jx == NULL || sr->px == NULL || sr->gy == NULL || sr->gx == NULL || sr->grow == NULL
        || sr->fminus == NULL || sr->fplus == NULL || sr->pold == NULL || pbar == NULL) {
        free(pbar);
        return fail_alloc(st, "could not allocate the sensitivities");
    }
    for (int k = 0; k < ns; k++) {
        /* Fused vector operations for CVODES' arrays of sensitivity vectors (cloned from these):
         * one call per operation on all of them instead of one per vector. */
        N_VEnableFusedOps_Serial(sr->yS[k], SUNTRUE);
        memcpy(N_VGetArrayPointer(sr->yS[k]), spec->s0 + (size_t)k * n, (size_t)n * sizeof(double));
        pbar[k] = spec->scale != NULL && spec->scale[k] > 0.0 && isfinite(spec->scale[k]) ? spec->scale[k] : 1.0;
    }
    flag = CVodeSensInit(mem, ns, sr->ism, fbg_cvode_sens_rhs, sr->yS);
    if (flag >= 0)
        flag = CVodeSetSensParams(mem, NULL, pbar, NULL); /* (CVODES copies pbar) */
    if (flag >= 0)
        flag = CVodeSensEEtolerances(mem);
    if (flag >= 0)
        flag = CVodeSetSensErrCon(mem, spec->no_error_control ? SUNFALSE : SUNTRUE);
    free(pbar);
    if (flag < 0) {
        report_setup_failure(st, run, "CVodeSensInit", flag);
        return st->flag;
    }
    return 0;
}

/* The sensitivities at t (within CVODE's last step) into run->sens->yS. */
static int sens_fetch(fbg_run *run, fbg_stats *st, void *mem, double t)
{
    int flag = CVodeGetSensDky(mem, t, 0, run->sens->yS);
    if (flag < 0) {
        report_setup_failure(st, run, "CVodeGetSensDky", flag);
        return 1;
    }
    return 0;
}

/* The jump of the sensitivities where surface k switched at (t, x); run->modes_before holds the
 * modes before the switch, run->pbuf those after it. */
static int sens_jump(fbg_run *run, fbg_stats *st, int k, double t, const double *x)
{
    const fbg_model *m = run->model;
    struct fbg_sens_run *sr = run->sens;
    int n = m->n_states, np = m->n_params, cols = n + np + 1;
    double gdot = 0.0, size = 0.0;

    memcpy(sr->pold, run->pbuf, (size_t)np * sizeof(double));
    memcpy(sr->pold + np, run->modes_before, (size_t)m->n_modes * sizeof(double));
    if (m->rhs(t, x, sr->pold, sr->fminus) != 0 || m->rhs(t, x, run->pbuf, sr->fplus) != 0
        || m->dgdxpt.values(t, x, sr->pold, sr->gx) != 0)
        return -1;
    for (int c = 0; c < cols; c++) {
        sr->grow[c] = 0.0;
        for (int e = m->dgdxpt.colptr[c]; e < m->dgdxpt.colptr[c + 1]; e++)
            if (m->dgdxpt.rowind[e] == k)
                sr->grow[c] = sr->gx[e];
    }
    for (int i = 0; i < n; i++) {
        gdot += sr->grow[i] * sr->fminus[i];
        size += fabs(sr->grow[i] * sr->fminus[i]);
    }
    gdot += sr->grow[n + np];
    size += fabs(sr->grow[n + np]);
    if (!(fabs(gdot) > 1e-10 * size) || !isfinite(gdot)) {
        if (st->sens_grazing++ == 0) {
            st->sens_grazing_t = t;
            st->sens_grazing_surface = k;
        }
        return 0;
    }
    for (int j = 0; j < sr->spec->n_sens; j++) {
        double *s = N_VGetArrayPointer(sr->yS[j]), rate = 0.0, dtau;
        const double *v = sr->spec->directions + (size_t)j * np;
        for (int i = 0; i < n; i++)
            rate += sr->grow[i] * s[i];
        for (int i = 0; i < np; i++)
            rate += sr->grow[n + i] * v[i];
        dtau = -rate / gdot;
        for (int i = 0; i < n; i++)
            s[i] += (sr->fminus[i] - sr->fplus[i]) * dtau;
    }
    st->sens_jumps++;
    return 0;
}

/* At a restart (switch_modes, after CVodeReInit at t): the jump of the first surface crossed,
 * then CVODES restarted with the sensitivities. */
static int sens_restart(fbg_run *run, fbg_stats *st, void *mem, double t, const double *x)
{
    int flag;
    for (int k = 0; k < run->model->n_modes; k++) {
        if (run->rootsfound[k] == 0)
            continue;
        if (sens_jump(run, st, k, t, x) != 0) {
            set_flag(st, FBG_ERR_OUTPUTS, "FBG_ERR_OUTPUTS");
            set_message(st, "the sensitivities' jump at the switch of surface %d at t = %.15g could not be evaluated",
                        k, t);
            return 1;
        }
        break;
    }
    flag = CVodeSensReInit(mem, run->sens->ism, run->sens->yS);
    if (flag < 0) {
        report_setup_failure(st, run, "CVodeSensReInit", flag);
        return 1;
    }
    return 0;
}

/* Output row `row` at (t, x): the state sensitivities as they are, the outputs' through dy/d[x, p]. */
static int sens_write_row(fbg_run *run, fbg_stats *st, int row, double t, const double *x)
{
    const fbg_model *m = run->model;
    struct fbg_sens_run *sr = run->sens;
    const fbg_sensitivity *spec = sr->spec;
    int n = m->n_states, np = m->n_params, ny = m->n_outputs;

    for (int k = 0; k < spec->n_sens; k++)
        memcpy(spec->xs_out + ((size_t)row * spec->n_sens + k) * n, N_VGetArrayPointer(sr->yS[k]),
               (size_t)n * sizeof(double));
    if (ny == 0)
        return 0;
    if (m->dydxp.values(t, x, run->params, sr->gy) != 0) {
        set_flag(st, FBG_ERR_OUTPUTS, "FBG_ERR_OUTPUTS");
        set_message(st, "the outputs' derivatives could not be evaluated at t_out[%d] = %.15g", row, t);
        return 1;
    }
    for (int k = 0; k < spec->n_sens; k++) {
        double *out = spec->ys_out + ((size_t)row * spec->n_sens + k) * ny;
        memset(out, 0, (size_t)ny * sizeof(double));
        csc_multiply_add(&m->dydxp, sr->gy, 0, n, N_VGetArrayPointer(sr->yS[k]), out);
        csc_multiply_add(&m->dydxp, sr->gy, n, np, spec->directions + (size_t)k * np, out);
    }
    return 0;
}

static void sens_free(fbg_run *run)
{
    struct fbg_sens_run *sr = run->sens;
    if (sr == NULL)
        return;
    if (sr->yS != NULL)
        N_VDestroyVectorArray(sr->yS, sr->spec->n_sens);
    free(sr->jx);
    free(sr->px);
    free(sr->gy);
    free(sr->gx);
    free(sr->grow);
    free(sr->fminus);
    free(sr->fplus);
    free(sr->pold);
    free(sr);
    run->sens = NULL;
}

/* The parameters copied into run->pbuf (with room for the modes behind them), the input slots
 * written at t0; the callbacks read it from then on.  Returns 0, or a nonzero code with st set. */
static int parameter_buffer(fbg_run *run, fbg_stats *st, double t0)
{
    const fbg_model *model = run->model;
    run->pbuf = (double *)malloc((size_t)(model->n_params + model->n_modes + 1) * sizeof(double));
    if (run->pbuf == NULL)
        return fail_alloc(st, "could not allocate the parameter buffer");
    if (model->n_params > 0)
        memcpy(run->pbuf, run->params, (size_t)model->n_params * sizeof(double));
    run->params = run->pbuf;
    inputs_at(run, t0);
    return 0;
}

/* Tabulated inputs: checked, their first piece from t0, and the buffer their values go into.
 * Returns 0, or a nonzero code with st set. */
static int init_inputs(fbg_run *run, fbg_stats *st, const fbg_options *options, double t0)
{
    if (fbg_inputs_check(run->model, options->inputs, st->message, sizeof st->message) != 0) {
        set_flag(st, FBG_ERR_BAD_INPUT, "FBG_ERR_BAD_INPUT");
        return st->flag;
    }
    if (fbg_inputs_begin(&run->inputs, run->model, options->inputs, t0) != 0)
        return fail_alloc(st, "could not allocate the input pieces");
    return run->inputs.n > 0 ? parameter_buffer(run, st, t0) : 0;
}

/* Models with switching: the modes live behind the parameters, frozen while CVODE steps and set
 * here from the live conditions at t0; a state exactly on a surface takes the side the trajectory
 * moves to.  Allocates the switching buffers of `run`.  Returns 0, or a nonzero code with st set. */
static int init_switching(fbg_run *run, fbg_stats *st, const fbg_options *options, double t0, const double *x0)
{
    const fbg_model *model = run->model;
    int n = model->n_states, k, rc;
    if (run->pbuf == NULL && parameter_buffer(run, st, t0) != 0)
        return st->flag;
    if (model->init_modes(t0, x0, run->pbuf, run->pbuf + model->n_params) != 0) {
        set_flag(st, FBG_ERR_INITIAL_RHS, "FBG_ERR_INITIAL_RHS");
        set_message(st, "the switching conditions could not be evaluated at t0 = %.15g", t0);
        return st->flag;
    }
    run->params = run->pbuf;
    /* settle_modes' probes (2 n + 2 n_modes), then the modes before a switch (n_modes) */
    run->work = (double *)malloc((size_t)(2 * n + 3 * model->n_modes) * sizeof(double));
    run->on_surface = (int *)calloc((size_t)model->n_modes, sizeof(int));
    run->rootsfound = (int *)calloc((size_t)model->n_modes, sizeof(int));
    run->timed_d = (double *)malloc((size_t)(4 * model->n_timed + 1) * sizeof(double));
    run->timed_off = (int *)calloc((size_t)model->n_timed + 1, sizeof(int));
    run->timed_slot = (int *)malloc((size_t)model->n_modes * sizeof(int));
    run->timed_counts = (long *)calloc((size_t)(2 * model->n_timed + 1), sizeof(long));
    if (run->work == NULL || run->on_surface == NULL || run->rootsfound == NULL || run->timed_d == NULL ||
        run->timed_off == NULL || run->timed_slot == NULL || run->timed_counts == NULL)
        return fail_alloc(st, "could not allocate the switching buffers");
    run->modes_before = run->work + 2 * n + 2 * model->n_modes;
    for (k = 0; k < model->n_modes; k++)
        run->timed_slot[k] = -1;
    for (k = 0; k < model->n_timed; k++)
        run->timed_slot[model->timed_surfaces[k]] = k;
    if (model->roots(t0, x0, run->pbuf, run->work) != 0) {
        set_flag(st, FBG_ERR_INITIAL_RHS, "FBG_ERR_INITIAL_RHS");
        set_message(st, "the switching surfaces could not be evaluated at t0 = %.15g", t0);
        return st->flag;
    }
    for (k = 0; k < model->n_modes; k++)
        run->on_surface[k] = fabs(run->work[k]) <= 1e-14;
    rc = settle_modes(run, st, options, t0, x0, run->on_surface, run->work, 1);
    if (rc < 0) {
        set_flag(st, FBG_ERR_INITIAL_RHS, "FBG_ERR_INITIAL_RHS");
        set_message(st, "the model could not be evaluated at t0 = %.15g", t0);
    }
    return rc;
}

/* Evaluate the RHS once at the initial point: a model that cannot be evaluated there deserves a
 * precise message, not CVODE's generic CV_FIRST_RHSFUNC_ERR. */
static int check_initial_rhs(fbg_run *run, fbg_stats *st, double t0, const double *x0)
{
    int n = run->model->n_states, i, rc;
    double *xdot0 = (double *)malloc((size_t)n * sizeof(double));
    if (xdot0 == NULL)
        return fail_alloc(st, "could not allocate the initial derivatives");
    rc = run->model->rhs(t0, x0, run->params, xdot0);
    if (rc != 0) {
        set_flag(st, FBG_ERR_INITIAL_RHS, "FBG_ERR_INITIAL_RHS");
        st->rhs_fail_code = rc;
        set_message(st, "right-hand side returned %d at t0 = %.15g", rc, t0);
    }
    for (i = 0; rc == 0 && i < n; i++) {
        if (!isfinite(xdot0[i])) {
            set_flag(st, FBG_ERR_INITIAL_RHS, "FBG_ERR_INITIAL_RHS");
            set_message(st,
                        "right-hand side is non-finite at t0 = %.15g: "
                        "xdot[%d] = %g is the first non-finite derivative",
                        t0, i, xdot0[i]);
            rc = 1;
        }
    }
    free(xdot0);
    return rc;
}

/* The SUNDIALS context (with our error handler), the state vector at x0, the linear solver. */
static int create_solver(fbg_run *run, fbg_stats *st, const fbg_options *options, const double *x0,
                         fbg_solver *sv)
{
    const fbg_model *model = run->model;
    int n = model->n_states, rc;
    if (SUNContext_Create(FBG_SUN_COMM_NULL, &sv->ctx) != 0 || sv->ctx == NULL) {
        sv->ctx = NULL;
        return fail_alloc(st, "SUNContext_Create failed");
    }
#if SUNDIALS_VERSION_MAJOR >= 7
    /* Replace the default handler (which logs to stderr) by ours. */
    if (SUNContext_ClearErrHandlers(sv->ctx) != SUN_SUCCESS ||
        SUNContext_PushErrHandler(sv->ctx, fbg_err_handler, run) != SUN_SUCCESS)
        return fail_alloc(st, "could not install the SUNDIALS error handler");
    /* In 7, warnings (e.g. "t + h = t") bypass the error handler and go to the logger,
     * which prints them on stdout; keep the library as quiet as 6 is. */
    {
        SUNLogger logger = NULL;
        if (SUNContext_GetLogger(sv->ctx, &logger) == SUN_SUCCESS && logger != NULL)
            (void)SUNLogger_SetWarningFilename(logger, "");
    }
#endif
    sv->y = N_VNew_Serial((sunindextype)n, sv->ctx);
    if (sv->y == NULL)
        return fail_alloc(st, "N_VNew_Serial failed");
    memcpy(N_VGetArrayPointer(sv->y), x0, (size_t)n * sizeof(double));

    jacobian_bandwidths(model, &run->band_upper, &run->band_lower);
    st->band_upper = run->band_upper;
    st->band_lower = run->band_lower;
    run->linear_solver = choose_linear_solver(model, options->linear_solver, run->band_upper, run->band_lower);
    st->linear_solver = run->linear_solver;
    sv->model = model;
    sv->linear_solver = run->linear_solver;
    rc = create_linear_solver(run, sv->y, sv->ctx, &sv->A, &sv->LS);
    sv->jx = run->jx;
    sv->newton = run->newton;
    if (rc != 0) {
        fail_alloc(st, "");
        set_message(st, "could not create the %s linear solver for %d states",
                    run->linear_solver == FBG_LINSOL_KLU ? "KLU"
                    : run->linear_solver == FBG_LINSOL_BAND ? "band"
                    : run->linear_solver == FBG_LINSOL_LU ? "generated sparse LU" : "dense", n);
        return st->flag;
    }
    return 0;
}

/* Each setup call either succeeds or ends the setup with its flag. */
#define FBG_SETUP(call_name, expr)                          \
    do {                                                    \
        int setup_flag_ = (expr);                           \
        if (setup_flag_ < 0) {                              \
            report_setup_failure(st, run, call_name, setup_flag_); \
            return st->flag;                                \
        }                                                   \
    } while (0)

/* CVODE (BDF, Newton) on the solver's objects, with its linear solver and root functions; the
 * settings of a run are set_run_options'. */
static int create_cvode(fbg_run *run, fbg_stats *st, double t0, fbg_solver *sv)
{
    const fbg_model *model = run->model;
    sv->mem = CVodeCreate(CV_BDF, sv->ctx);
    if (sv->mem == NULL)
        return fail_alloc(st, "CVodeCreate(CV_BDF) failed");
#if SUNDIALS_VERSION_MAJOR < 7
    FBG_SETUP("CVodeSetErrHandlerFn", CVodeSetErrHandlerFn(sv->mem, fbg_err_handler, run));
#endif
    FBG_SETUP("CVodeInit", CVodeInit(sv->mem, fbg_cvode_rhs, t0, sv->y));
    FBG_SETUP("CVodeSetLinearSolver", CVodeSetLinearSolver(sv->mem, sv->LS, sv->A));
    if (run->linear_solver == FBG_LINSOL_DENSE || run->linear_solver == FBG_LINSOL_BAND)
        FBG_SETUP("CVodeSetJacFn", CVodeSetJacFn(sv->mem, fbg_cvode_jac));
    if (model->n_modes > 0)
        FBG_SETUP("CVodeRootInit", CVodeRootInit(sv->mem, model->n_modes, fbg_cvode_roots));
    return 0;
}

/* Can the workspace's objects serve this run?  They must have been made for this model and linear
 * solver.  A model with surfaces of time alone sets CVODE's stop time, which outlives a run in
 * SUNDIALS 6.4 (it has no CVodeClearStopTime): its runs start from new objects. */
static int solver_reusable(const fbg_solver *sv, const fbg_model *model, int linear_solver)
{
    return sv->mem != NULL && sv->model == model && sv->linear_solver == linear_solver;
}

/* What CVodeReInit does not set back, so that the objects of such a run cannot serve the next one
 * (fbg_simulate_in frees them after it): a stop time (surfaces of time alone, breakpoints of input
 * tables; SUNDIALS 6 cannot clear one) and CVODES' sensitivities. */
static int outlives_reinit(const fbg_run *run, const fbg_options *options)
{
    return run->model->n_timed > 0 || run->inputs.n > 0 || options->sensitivity != NULL;
}

/* The workspace's objects restarted at (t0, x0) for a new run, as if made anew: CVodeReInit sets
 * the step, order, history and counters back, the root functions are initialised again (CVODE keeps
 * per root whether it is active, and that must not carry over from the last run), and the KLU
 * solver keeps its symbolic analysis (fbg_klu_initialize; the pattern is the model's). */
static int reuse_solver(fbg_run *run, fbg_stats *st, const double *x0, double t0, fbg_solver *sv)
{
    const fbg_model *model = run->model;
    memcpy(N_VGetArrayPointer(sv->y), x0, (size_t)model->n_states * sizeof(double));
    run->jx = sv->jx;
    run->newton = sv->newton;
#if SUNDIALS_VERSION_MAJOR >= 7
    if (SUNContext_ClearErrHandlers(sv->ctx) != SUN_SUCCESS ||
        SUNContext_PushErrHandler(sv->ctx, fbg_err_handler, run) != SUN_SUCCESS)
        return fail_alloc(st, "could not install the SUNDIALS error handler");
#else
    FBG_SETUP("CVodeSetErrHandlerFn", CVodeSetErrHandlerFn(sv->mem, fbg_err_handler, run));
#endif
    FBG_SETUP("CVodeReInit", CVodeReInit(sv->mem, t0, sv->y));
    if (model->n_modes > 0) {
        FBG_SETUP("CVodeRootInit", CVodeRootInit(sv->mem, 0, NULL));
        FBG_SETUP("CVodeRootInit", CVodeRootInit(sv->mem, model->n_modes, fbg_cvode_roots));
    }
    return 0;
}

/* The run's tolerances times `scale` (1: as given; refinement's tighter ones) set in CVODE, which
 * keeps its own copies.  0, or st->flag with st set. */
static int set_tolerances(fbg_run *run, fbg_stats *st, const fbg_options *o, fbg_solver *sv, double scale)
{
    int n = run->model->n_states;
    if (o->n_atol == n && n != 1) {
        double *a;
        if (sv->abstol == NULL && (sv->abstol = N_VNew_Serial((sunindextype)n, sv->ctx)) == NULL)
            return fail_alloc(st, "N_VNew_Serial failed");
        a = N_VGetArrayPointer(sv->abstol);
        for (int j = 0; j < n; j++)
            a[j] = o->atol[j] * scale;
        FBG_SETUP("CVodeSVtolerances", CVodeSVtolerances(sv->mem, o->rtol * scale, sv->abstol));
    } else {
        FBG_SETUP("CVodeSStolerances", CVodeSStolerances(sv->mem, o->rtol * scale, o->atol[0] * scale));
    }
    return 0;
}

/* The settings of this run: every one is set, also to its default, so that a reused CVODE memory
 * keeps nothing of the run before. */
static int set_run_options(fbg_run *run, fbg_stats *st, const fbg_options *options, fbg_solver *sv)
{
    FBG_SETUP("CVodeSetUserData", CVodeSetUserData(sv->mem, run));
    /* (after the user data: CVODE hands the callback the user data it has when it is set) */
    if (run->newton != NULL)
        FBG_SETUP("CVodeSetLinSysFn", CVodeSetLinSysFn(sv->mem, fbg_cvode_linsys));
    if (set_tolerances(run, st, options, sv, 1.0) != 0)
        return st->flag;
    /* A negative value would disable CVODE's work limit altogether; keep a
     * limit so a runaway model cannot hang the caller. */
    FBG_SETUP("CVodeSetMaxNumSteps",
              CVodeSetMaxNumSteps(sv->mem, options->max_steps > 0 ? (long int)options->max_steps
                                                                  : FBG_DEFAULT_MAX_STEPS));
    FBG_SETUP("CVodeSetInitStep", CVodeSetInitStep(sv->mem, options->h_init));  /* 0: CVODE's estimate */
    FBG_SETUP("CVodeSetMaxStep", CVodeSetMaxStep(sv->mem, options->h_max));    /* 0: unlimited */
    FBG_SETUP("CVodeSetMaxOrd", CVodeSetMaxOrd(sv->mem, options->max_order > 0 ? options->max_order : 5));
    FBG_SETUP("CVodeSetDeltaGammaMaxLSetup",  /* (a negative value: CVODE's default) */
              CVodeSetDeltaGammaMaxLSetup(sv->mem, options->delta_gamma_max > 0.0 ? options->delta_gamma_max : -1.0));
    FBG_SETUP("CVodeSetLSetupFrequency", CVodeSetLSetupFrequency(sv->mem, options->lsetup_frequency));
    FBG_SETUP("CVodeSetStabLimDet", CVodeSetStabLimDet(sv->mem, options->stability_limit_detection > 0));
    return 0;
}

/* At a breakpoint of the input tables (tret): the next piece starts, and CVODE restarts there, as at
 * a switch: its history is that of the piece before, across a jump (held table) or a kink (linear
 * table) of the input.  (Going on with that history across a kink, without the restart, is cheaper
 * on a densely sampled signal but its error stops following the tolerances: bench/inputs.py.)  A
 * surface that the input's jump carried across zero switches here, since CVODE sees no sign change
 * of a root function across a restart.  Returns 0, or 1 with st->flag set. */
static int restart_at_breakpoint(fbg_run *run, fbg_stats *st, const fbg_options *o, void *mem, double tret,
                                 N_Vector y, fbg_interval *interval, long max_interval_events)
{
    const fbg_model *m = run->model;
    int k, due = 0, flag;
    fbg_inputs_piece(&run->inputs, tret);
    inputs_at(run, tret);
    if (m->n_modes > 0) {
        if (m->roots(tret, N_VGetArrayPointer(y), run->pbuf, run->work) != 0) {
            set_flag(st, FBG_ERR_OUTPUTS, "FBG_ERR_OUTPUTS");
            set_message(st, "the switching surfaces could not be evaluated at t = %.15g", tret);
            return 1;
        }
        for (k = 0; k < m->n_modes; k++) {
            run->rootsfound[k] = !disagrees(run, k, run->work[k]) ? 0 : run->pbuf[m->n_params + k] != 0.0 ? -1 : 1;
            due |= run->rootsfound[k] != 0;
        }
    }
    if (due) { /* (switch_modes restarts CVODE too) */
        if (switch_modes(run, st, o, mem, tret, y, interval, max_interval_events))
            return 1;
    } else {
        collect_stats(mem, st); /* ReInit zeroes CVODE's counters */
        flag = CVodeReInit(mem, tret, y);
        if (flag < 0) {
            report_setup_failure(st, run, "CVodeReInit", flag);
            return 1;
        }
    }
    /* After the last breakpoint: CVODE keeps a stop time across ReInit (SUNDIALS 6 cannot clear it),
     * and one at tret would refuse the next call. */
    if (!isfinite(run->inputs.piece_end) && CVodeSetStopTime(mem, DBL_MAX) < 0) {
        report_setup_failure(st, run, "CVodeSetStopTime", CV_ILL_INPUT);
        return 1;
    }
    return 0;
}

/* Never step past the next breakpoint of the input tables: CVODE stops there (*target moves to it
 * if it comes before).  A stop that the scan of the surfaces of time alone set earlier stays.  If
 * CVODE's last step already ended on the breakpoint (it returned at an output time before it, by
 * interpolation), the output times before the breakpoint are interpolated in that step, and the
 * next piece starts at the breakpoint once they are done.  Returns 0, or 1 with st->flag set. */
static int stop_at_breakpoint(fbg_run *run, fbg_stats *st, const fbg_options *o, void *mem, N_Vector y,
                              fbg_interval *interval, long max_interval_events, double *target)
{
    double b = run->inputs.piece_end;
    sunrealtype tn = 0.0;
    int flag;
    if (!isfinite(b))
        return 0;
    if (CVodeGetCurrentTime(mem, &tn) == CV_SUCCESS && (double)tn >= b - 4.0 * DBL_EPSILON * fabs(b)) {
        if (b - *target > 4.0 * DBL_EPSILON * fabs(b))
            return 0; /* an output time before the breakpoint: CVODE interpolates it in its last step */
        flag = CVodeGetDky(mem, b, 0, y);
        if (flag < 0) {
            report_setup_failure(st, run, "CVodeGetDky", flag);
            return 1;
        }
        if (restart_at_breakpoint(run, st, o, mem, b, y, interval, max_interval_events))
            return 1;
        b = run->inputs.piece_end;
        if (!isfinite(b))
            return 0;
    }
    if (b < *target || run->model->n_timed == 0) {
        flag = CVodeSetStopTime(mem, b);
        if (flag < 0) {
            report_setup_failure(st, run, "CVodeSetStopTime", flag);
            return 1;
        }
    }
    if (b < *target)
        *target = b;
    return 0;
}

/* The solver of a run: the workspace's objects restarted if they fit (solver_reusable), else made
 * anew; then the run's settings. */
static int prepare_solver(fbg_run *run, fbg_stats *st, const fbg_options *options, const double *x0, double t0,
                          fbg_solver *sv)
{
    const fbg_model *model = run->model;
    int upper, lower, rc;
    jacobian_bandwidths(model, &upper, &lower);
    if (solver_reusable(sv, model, choose_linear_solver(model, options->linear_solver, upper, lower))) {
        run->band_upper = st->band_upper = upper;
        run->band_lower = st->band_lower = lower;
        run->linear_solver = st->linear_solver = sv->linear_solver;
        rc = reuse_solver(run, st, x0, t0, sv);
    } else {
        free_solver(sv);
        rc = create_solver(run, st, options, x0, sv);
        if (rc == 0)
            rc = create_cvode(run, st, t0, sv);
    }
    if (rc == 0)
        rc = set_run_options(run, st, options, sv);
    if (rc != 0)
        free_solver(sv); /* (a workspace left half made would not be reusable) */
    return rc;
}

/* Integrate from the last output time (interval.t_start) to ti, switching modes at every
 * crossing; y holds the state at ti on return.  Returns 0, or nonzero with st set. */
static int integrate_interval(fbg_run *run, fbg_stats *st, const fbg_options *options, fbg_solver *sv,
                              double t_start, double ti, long max_interval_events)
{
    const fbg_model *model = run->model;
    void *mem = sv->mem;
    sunrealtype tret = t_start;
    fbg_interval interval;
    int rc, flag;
    memset(&interval, 0, sizeof interval);
    interval.t_start = t_start;
    interval.t_end = ti;
    reset_interval_diagnostics(run);
    run->have_cv_msg = 0;
    for (;;) {
        double target = ti;
        if (model->n_timed > 0) {
            /* Stop CVODE just past the next crossing of a surface of time alone. */
            rc = advance_timed_stop(run, st, mem, sv->y, ti, &target);
            if (rc > 0) { /* CVODE stopped past a crossing it did not report: switch here */
                memset(run->rootsfound, 0, (size_t)model->n_modes * sizeof(int));
                run->rootsfound[rc - 1] = run->pbuf[model->n_params + rc - 1] != 0.0 ? -1 : 1;
                CVodeGetCurrentTime(mem, &tret);
                if (switch_modes(run, st, options, mem, (double)tret, sv->y, &interval, max_interval_events))
                    return 1;
                continue;
            }
            if (rc < 0)
                return 1;
        }
        if (run->inputs.n > 0) {
            long steps = -1;
            sunrealtype tn = 0.0;
            if (stop_at_breakpoint(run, st, options, mem, sv->y, &interval, max_interval_events, &target) != 0)
                return 1;
            /* Restarted at a breakpoint within roundoff of ti: y is the state there (CVODE would refuse
             * an output time that close to its start). */
            if (CVodeGetNumSteps(mem, &steps) == CV_SUCCESS && steps == 0 &&
                CVodeGetCurrentTime(mem, &tn) == CV_SUCCESS && fabs(ti - (double)tn) <= 4.0 * DBL_EPSILON * fabs(ti))
                return 0;
        }
        flag = CVode(mem, target, sv->y, &tret, CV_NORMAL);
        if (flag < 0) {
            report_cvode_failure(st, run, mem, flag, ti);
            return 1;
        }
        if (run->sens != NULL && sens_fetch(run, st, mem, (double)tret) != 0)
            return 1;
        if (flag != CV_ROOT_RETURN) {
            if (run->inputs.n > 0 && (double)tret >= run->inputs.piece_end
                && restart_at_breakpoint(run, st, options, mem, (double)tret, sv->y, &interval, max_interval_events))
                return 1;
            if (target < ti && !is_initial_time(ti, (double)tret))
                continue; /* at a scan's stop: scan on from there */
            return 0;
        }
        /* A switching surface was crossed: flip its mode and restart the integrator there. */
        FBG_SETUP("CVodeGetRootInfo", CVodeGetRootInfo(mem, run->rootsfound));
        if (switch_modes(run, st, options, mem, (double)tret, sv->y, &interval, max_interval_events))
            return 1;
        if (is_initial_time(ti, (double)tret))
            return 0; /* the switch fell on the output time itself */
    }
}
#undef FBG_SETUP

static void free_run(fbg_run *run)
{
    free(run->pbuf);
    free(run->rootsfound);
    free(run->on_surface);
    free(run->work);
    free(run->timed_d);
    free(run->timed_off);
    free(run->timed_slot);
    free(run->timed_counts);
    free(run->refine_modes);
    free(run->refine_lo);
    free(run->refine_hi);
    fbg_inputs_free(&run->inputs);
}

/* ------------------------------------------------------------------ */
/* Invariant-driven refinement                                          */
/* ------------------------------------------------------------------ */

/* A conserved quantity is not part of CVODE's error test, so the local errors of many steps add up
 * in it: global error control on a declared invariant.  A `constant` invariant with value v and
 * tolerance tol has, at row i of a run over [t_0, t_N], the spread S_i = max - min of v over rows
 * 0 .. i and the budget B_i = tol_i (a + (1 - a) (t_i - t_0) / (t_N - t_0)), a = FBG_REFINE_AT_ONCE:
 * a fixed part of the tolerance from the start, the rest in a line in time.  Output interval i
 * (rows i-1 .. i) overspends when
 *   S_i > B_i                                                  (over its budget) and
 *   S_i - S_{i-1} > share_i = tol_i (1 - a) (t_i - t_{i-1}) / (t_N - t_0)   (by its own drift),
 * the second keeping an interval from being refined for spread that earlier ones left.  Where tol
 * does not decrease, a run in which no interval overspends has S_i <= B_i at every row (induction:
 * S_i <= max(B_i, S_{i-1} + share_i) and B_{i-1} + share_i <= B_i), so ptp(v) <= B_N = tol_N over
 * the run and |v_i - v_0| <= tol_i at each row.  An overspent interval is integrated again from its
 * start (the state of row i-1, the modes and input piece there) with the tolerances times factor^k,
 * k = 1 .. max_refinements, until it does not overspend or its overspend did not halve (no
 * integration error); what the last attempt leaves stands (counted in refine_unresolved), and the
 * check on the rows (fbg_check_invariants) reports it.  The next interval restarts CVODE at row i.
 * (a = 0, a line from zero, leaves the first intervals, where a run's start makes its switching
 * cascade, a tiny budget: refining there cost the finger's scenario 1 3.2x the steps,
 * bench/results/energy_balance.md.) */
#define FBG_REFINE_AT_ONCE 0.5
#define FBG_REFINE_FACTOR 0.1
#define FBG_REFINE_RTOL_FLOOR 1e-14  /* below this CVODE's error test meets roundoff */

/* 0 if the refinement settings can be used, else FBG_ERR_BAD_INPUT with the cause in st. */
static int check_refinement(const fbg_model *m, const fbg_options *o, fbg_stats *st)
{
    const char *why = NULL;
    if (o->max_refinements <= 0)
        return FBG_OK;
    if (o->sensitivity != NULL)
        why = "cannot be combined with sensitivities (a refined interval would need their state restored too)";
    else if (m->n_timed > 0)
        why = "is not supported for models with surfaces of time alone (their scan ahead of CVODE is not restored)";
    else if (o->invariants == NULL || o->n_invariants <= 0)
        why = "needs the invariants (options.invariants, n_invariants > 0)";
    else if (!(o->refine_factor >= 0.0 && o->refine_factor < 1.0))
        why = "needs refine_factor in [0, 1) (0: 0.1)";
    for (int k = 0; why == NULL && k < o->n_invariants; k++) {
        const fbg_invariant *inv = &o->invariants[k];
        if (inv->value < 0 || inv->value >= m->n_outputs
            || (inv->kind == 0 && (inv->tol < 0 || inv->tol >= m->n_outputs)))
            why = "was given an invariant whose output indices are outside the model's outputs";
    }
    if (why == NULL)
        return FBG_OK;
    set_flag(st, FBG_ERR_BAD_INPUT, "FBG_ERR_BAD_INPUT");
    set_message(st, "invariant refinement (max_refinements = %d) %s", o->max_refinements, why);
    return FBG_ERR_BAD_INPUT;
}

/* How far output interval i (i >= 1) overspends a constant invariant (the rule above): the largest
 * (S_i - S_{i-1}) / max(B_i - S_{i-1}, share_i) of those overspent (+inf: not finite), 0 if none is.
 * lo, hi: per invariant, the least and greatest value on rows 0 .. i-1. */
static double interval_overspent(const fbg_options *o, int n_outputs, const double *t_out, int n_out,
                                 const double *y_out, int i, const double *lo, const double *hi)
{
    const double *row = y_out + (size_t)i * n_outputs;
    double span = t_out[n_out - 1] - t_out[0], worst = 0.0, at_once = FBG_REFINE_AT_ONCE;
    for (int k = 0; k < o->n_invariants; k++) {
        const fbg_invariant *inv = &o->invariants[k];
        double v, tol, share, spread_before, spread, budget, room;
        if (inv->kind != 0)
            continue; /* (a comparison has no tolerance: checked, not refined) */
        v = row[inv->value];
        tol = row[inv->tol];
        if (!isfinite(v) || !isfinite(tol))
            return INFINITY;
        share = tol * (1.0 - at_once) * (t_out[i] - t_out[i - 1]) / span;
        budget = tol * (at_once + (1.0 - at_once) * (t_out[i] - t_out[0]) / span);
        spread_before = hi[k] - lo[k];
        spread = fmax(hi[k], v) - fmin(lo[k], v);
        room = fmax(budget - spread_before, share);
        if (spread > budget && spread - spread_before > share)
            worst = fmax(worst, room > 0.0 ? (spread - spread_before) / room : INFINITY);
    }
    return worst;
}

/* Row i's invariant values folded into their least and greatest so far (row 0: they start there). */
static void note_spread(fbg_run *run, const fbg_options *o, const double *y_out, int i)
{
    int n_outputs = run->model->n_outputs;
    for (int k = 0; k < o->n_invariants; k++) {
        double v = y_out[(size_t)i * n_outputs + o->invariants[k].value];
        run->refine_lo[k] = i == 0 ? v : fmin(run->refine_lo[k], v);
        run->refine_hi[k] = i == 0 ? v : fmax(run->refine_hi[k], v);
    }
}

/* CVODE restarted at (t, sv->y) with the run's tolerances times `scale`.  (Tolerances are changed
 * at a restart only: SUNDIALS 6 sets the error weights' data in the first step after (Re)Init, and
 * CVodeSStolerances between two steps leaves it unset.) */
static int restart_scaled(fbg_run *run, fbg_stats *st, const fbg_options *o, fbg_solver *sv, double t, double scale)
{
    const fbg_model *m = run->model;
    int flag;
    collect_stats(sv->mem, st); /* ReInit zeroes CVODE's counters */
    flag = CVodeReInit(sv->mem, t, sv->y);
    if (flag >= 0 && m->n_modes > 0) { /* (CVODE keeps per root whether it is active) */
        flag = CVodeRootInit(sv->mem, 0, NULL);
        if (flag >= 0)
            flag = CVodeRootInit(sv->mem, m->n_modes, fbg_cvode_roots);
    }
    if (flag < 0) {
        report_setup_failure(st, run, "CVodeReInit", flag);
        return 1;
    }
    return set_tolerances(run, st, o, sv, scale) != 0;
}

/* CVODE restarted at the start of the interval (t_start, x_start, the modes and input piece
 * saved there), with the tolerances times `scale`; the events of the attempt undone. */
static int restart_interval(fbg_run *run, fbg_stats *st, const fbg_options *o, fbg_solver *sv, double t_start,
                            const double *x_start, long events, int last_surface, double scale)
{
    const fbg_model *m = run->model;
    memcpy(N_VGetArrayPointer(sv->y), x_start, (size_t)m->n_states * sizeof(double));
    if (m->n_modes > 0)
        memcpy(run->pbuf + m->n_params, run->refine_modes, (size_t)m->n_modes * sizeof(double));
    if (run->inputs.n > 0)
        fbg_inputs_piece(&run->inputs, t_start);
    inputs_at(run, t_start);
    st->n_events = events;
    st->last_surface = last_surface;
    return restart_scaled(run, st, o, sv, t_start, scale);
}

/* A refined attempt failed (too much work, say): the interval once more at the run's own
 * tolerances from its start, and it counts as unresolved. */
static int retry_unrefined(fbg_run *run, fbg_stats *st, const fbg_options *o, fbg_solver *sv, const double *t_out,
                           int i, const double *x_start, long events, int last_surface, long max_interval_events)
{
    set_flag(st, FBG_OK, "FBG_OK");
    st->message[0] = '\0';
    st->refine_unresolved++;
    return restart_interval(run, st, o, sv, t_out[i - 1], x_start, events, last_surface, 1.0)
           || integrate_interval(run, st, o, sv, t_out[i - 1], t_out[i], max_interval_events);
}

/* Output interval i (i >= 1, from row i-1 whose state is x_start) integrated, and again at tighter
 * tolerances while it overspends an invariant; row i's outputs are written.  Returns 0, or 1 with
 * st set.  Without an overspent interval the run is the one without refinement, bit for bit. */
static int integrate_refined(fbg_run *run, fbg_stats *st, const fbg_options *o, fbg_solver *sv,
                             const double *t_out, int n_out, int i, const double *x_start, double *y_out,
                             long max_interval_events)
{
    const fbg_model *m = run->model;
    double factor = o->refine_factor > 0.0 ? o->refine_factor : FBG_REFINE_FACTOR, scale = 1.0;
    double over, last_over = INFINITY;
    long events = st->n_events;
    int last_surface = st->last_surface, attempt;
    if (m->n_modes > 0)
        memcpy(run->refine_modes, run->pbuf + m->n_params, (size_t)m->n_modes * sizeof(double));
    if (integrate_interval(run, st, o, sv, t_out[i - 1], t_out[i], max_interval_events))
        return 1;
    for (attempt = 1;; attempt++) {
        inputs_at(run, t_out[i]);
        if (write_outputs(m, run->params, t_out[i], N_VGetArrayPointer(sv->y), y_out, i, st) != FBG_OK)
            return 1;
        over = interval_overspent(o, m->n_outputs, t_out, n_out, y_out, i, run->refine_lo, run->refine_hi);
        if (over == 0.0)
            break;
        /* A drift that tighter tolerances did not halve is no integration error (a loss the model
         * has, a wrong invariant): refining it further would only cost. */
        if (attempt > o->max_refinements || !(over <= 0.5 * last_over)
            || (o->rtol > 0.0 && o->rtol * scale * factor < FBG_REFINE_RTOL_FLOOR)) {
            st->refine_unresolved++;
            break;
        }
        last_over = over;
        scale *= factor;
        st->refinements++;
        st->refined_intervals += attempt == 1;
        if (scale < st->refine_tightest)
            st->refine_tightest = scale;
        if (restart_interval(run, st, o, sv, t_out[i - 1], x_start, events, last_surface, scale))
            return 1;
        if (integrate_interval(run, st, o, sv, t_out[i - 1], t_out[i], max_interval_events)) {
            if (retry_unrefined(run, st, o, sv, t_out, i, x_start, events, last_surface, max_interval_events))
                return 1;
            scale = 1.0;
            inputs_at(run, t_out[i]);
            return write_outputs(m, run->params, t_out[i], N_VGetArrayPointer(sv->y), y_out, i, st) != FBG_OK;
        }
    }
    /* The next interval starts afresh from row i at the run's own tolerances, as after a switch. */
    return scale != 1.0 && restart_scaled(run, st, o, sv, t_out[i], 1.0);
}

/* The refinement's buffers (the modes at an interval's start, the invariants' least and greatest
 * values so far). */
static int begin_refinement(fbg_run *run, fbg_stats *st, const fbg_options *o)
{
    if (check_refinement(run->model, o, st) != FBG_OK)
        return 1;
    if (o->max_refinements <= 0)
        return 0;
    if (run->model->n_modes > 0) {
        run->refine_modes = malloc((size_t)run->model->n_modes * sizeof(double));
        if (run->refine_modes == NULL)
            return fail_alloc(st, "out of memory (refinement)");
    }
    run->refine_lo = malloc((size_t)o->n_invariants * sizeof(double));
    run->refine_hi = malloc((size_t)o->n_invariants * sizeof(double));
    if (run->refine_lo == NULL || run->refine_hi == NULL)
        return fail_alloc(st, "out of memory (refinement)");
    return 0;
}

/* One output interval, refined if asked (the first interval that has a row before it); *written:
 * whether row i's outputs are written already (the refinement judges the interval by them). */
static int integrate_output_interval(fbg_run *run, fbg_stats *st, const fbg_options *o, fbg_solver *sv,
                                     const double *t_out, int n_out, int i, double t0, const double *x_out,
                                     double *y_out, long max_interval_events, int *written)
{
    *written = o->max_refinements > 0 && i > 0;
    if (*written) {
        if (i == 1)
            note_spread(run, o, y_out, 0);
        if (integrate_refined(run, st, o, sv, t_out, n_out, i, x_out + (size_t)(i - 1) * (size_t)run->model->n_states,
                              y_out, max_interval_events))
            return 1;
        note_spread(run, o, y_out, i);
        return 0;
    }
    return integrate_interval(run, st, o, sv, i > 0 ? t_out[i - 1] : t0, t_out[i], max_interval_events);
}

/* When the progress callback was last called (now_seconds()) and whether it has been. */
typedef struct fbg_progress_clock {
    double last_call;
    int called;
} fbg_progress_clock;

/* After an output row at t: call the progress callback if its interval has passed since the
 * last call, and at the last output time if it has been called before (a short run costs no
 * call, a bar that shows a long one reaches its end).  Returns nonzero if it asked to stop. */
static int report_progress(const fbg_options *o, const fbg_solver *sv, fbg_stats *st, double t, double t_end,
                           fbg_progress_clock *clock)
{
    long steps = 0;
    double now;
    if (o->progress == NULL)
        return 0;
    now = now_seconds();
    if (now - clock->last_call < o->progress_interval && !(t >= t_end && clock->called))
        return 0;
    clock->last_call = now;
    clock->called = 1;
    if (sv != NULL && sv->mem != NULL && CVodeGetNumSteps(sv->mem, &steps) != CV_SUCCESS)
        steps = 0;
    if (o->progress(o->progress_user, t, t_end, st->steps + steps) == 0)
        return 0;
    set_flag(st, FBG_ERR_INTERRUPTED, "FBG_ERR_INTERRUPTED");
    set_message(st, "interrupted at t = %.15g (the progress callback asked to stop)", t);
    return 1;
}

/* A model without storage elements has nothing to integrate: its outputs are algebraic
 * functions of t and the parameters. */
static int outputs_only(fbg_run *run, const double *x0, const double *t_out,
                        int n_out, const fbg_options *options, double *y_out, fbg_stats *st)
{
    fbg_progress_clock clock = {now_seconds(), 0};
    for (int i = 0; i < n_out; i++) {
        if (run->inputs.n > 0)
            fbg_inputs_piece(&run->inputs, t_out[i]);
        inputs_at(run, t_out[i]);
        if (write_outputs(run->model, run->params, t_out[i], x0, y_out, i, st) != FBG_OK)
            return st->flag;
        st->n_written = i + 1;
        st->t_reached = t_out[i];
        if (report_progress(options, NULL, st, t_out[i], t_out[n_out - 1], &clock))
            return st->flag;
    }
    set_message(st, "ok (model has no states)");
    return st->flag;
}

static void init_stats(fbg_stats *st, double t0)
{
    memset(st, 0, sizeof *st);
    st->band_upper = st->band_lower = -1;
    st->last_surface = st->unresolved_surface = -1;
    st->unresolved_t = -1.0;
    st->sens_grazing_t = -1.0;
    st->sens_grazing_surface = -1;
    st->refine_tightest = 1.0;
    st->t_reached = t0;
    st->t_solver = t0;
    set_flag(st, FBG_OK, "FBG_OK");
}

int fbg_simulate(const fbg_model *model, const double *params,
                 const double *x0, double t0,
                 const double *t_out, int n_out,
                 const fbg_options *options,
                 double *x_out, double *y_out, fbg_stats *stats)
{
    return fbg_simulate_in(NULL, model, params, x0, t0, t_out, n_out, options, x_out, y_out, stats);
}

int fbg_simulate_in(fbg_workspace *workspace, const fbg_model *model, const double *params,
                    const double *x0, double t0, const double *t_out, int n_out,
                    const fbg_options *options, double *x_out, double *y_out, fbg_stats *stats)
{
    fbg_stats local_stats;
    fbg_stats *st = stats != NULL ? stats : &local_stats;
    fbg_run run;
    fbg_solver local_solver, *sv = workspace != NULL ? workspace : &local_solver;
    long max_interval_events;
    double started_at;
    fbg_progress_clock clock;
    int n, i, rc, started = 0;

    init_stats(st, t0);
    rc = validate_inputs(model, params, x0, t0, t_out, n_out, options, x_out, y_out, st);
    if (rc != FBG_OK) {
        set_flag(st, rc, "FBG_ERR_BAD_INPUT");
        return st->flag;
    }
    n = model->n_states;
    if (n == 0 && options->sensitivity != NULL)
        return sens_bad(st, "the model has no states");
    memset(&run, 0, sizeof run);
    if (workspace == NULL)
        memset(&local_solver, 0, sizeof local_solver);
    run.model = model;
    run.params = params;
    run.profile = options->profile;
    started_at = run.profile ? now_seconds() : 0.0;
    if (init_inputs(&run, st, options, t0) != 0)
        goto cleanup;
    if (n == 0) {
        outputs_only(&run, x0, t_out, n_out, options, y_out, st);
        goto cleanup;
    }
    if ((model->n_modes > 0 && init_switching(&run, st, options, t0, x0) != 0)
        || check_initial_rhs(&run, st, t0, x0) != 0
        || prepare_solver(&run, st, options, x0, t0, sv) != 0
        || (options->sensitivity != NULL && sens_setup(&run, st, options->sensitivity, sv->mem, sv->y) != 0)
        || begin_refinement(&run, st, options) != 0)
        goto cleanup;

    max_interval_events = options->max_events_per_interval > 0 ? options->max_events_per_interval : 10000L;
    clock.last_call = now_seconds();
    clock.called = 0;
    for (i = 0; i < n_out; i++) {
        double *xrow = x_out + (size_t)i * (size_t)n;
        double ti = t_out[i];
        int written = 0;
        if (!started && is_initial_time(ti, t0)) {
            memcpy(xrow, x0, (size_t)n * sizeof(double));
        } else {
            started = 1;
            if (integrate_output_interval(&run, st, options, sv, t_out, n_out, i, t0, x_out, y_out,
                                          max_interval_events, &written))
                goto cleanup;
            memcpy(xrow, N_VGetArrayPointer(sv->y), (size_t)n * sizeof(double));
        }
        inputs_at(&run, ti);
        if ((!written && write_outputs(model, run.params, ti, xrow, y_out, i, st) != FBG_OK)
            || (run.sens != NULL && sens_write_row(&run, st, i, ti, xrow) != 0))
            goto cleanup;
        st->n_written = i + 1;
        st->t_reached = ti;
        st->t_solver = ti;
        if (report_progress(options, sv, st, ti, t_out[n_out - 1], &clock))
            goto cleanup;
    }
    set_message(st, "ok");

cleanup:
    sens_free(&run);
    if (sv->mem != NULL)
        collect_stats(sv->mem, st);
    st->lu_fallbacks = take_lu_fallbacks(sv->LS);
    if (workspace == NULL || outlives_reinit(&run, options))
        free_solver(sv);
    if (run.profile) {
        st->time_total = now_seconds() - started_at;
        st->time_rhs = run.time_rhs;
        st->time_jac = run.time_jac;
    }
    free_run(&run);
    return st->flag;
}

/* ------------------------------------------------------------------ */
/* Profiling kernels                                                    */
/* ------------------------------------------------------------------ */

int fbg_profile_kernels(const fbg_model *model, const double *params, double t, const double *x,
                        int linear_solver, long repeats, double out[4])
{
    int n = model->n_states, rc = FBG_OK;
    long r;
    double start, *xdot = NULL;
    SUNContext ctx = NULL;
    N_Vector y = NULL, b = NULL;
    SUNMatrix A = NULL;
    SUNLinearSolver LS = NULL;
    fbg_run run;

    out[0] = out[1] = out[2] = out[3] = 0.0;
    if (n <= 0 || repeats <= 0 || linear_solver < FBG_LINSOL_AUTO || linear_solver > FBG_LINSOL_LU ||
        (linear_solver == FBG_LINSOL_BAND && model->jacobian == NULL) ||
        (linear_solver == FBG_LINSOL_LU && (model->jacobian == NULL || model->lu.factor == NULL)))
        return FBG_ERR_BAD_INPUT;
    memset(&run, 0, sizeof run);
    run.model = model;
    run.params = params;
    jacobian_bandwidths(model, &run.band_upper, &run.band_lower);
    run.linear_solver = choose_linear_solver(model, linear_solver, run.band_upper, run.band_lower);
    xdot = (double *)malloc((size_t)n * sizeof(double));
    if (xdot == NULL || SUNContext_Create(FBG_SUN_COMM_NULL, &ctx) != 0) {
        rc = FBG_ERR_ALLOC;
        goto done;
    }
    start = now_seconds();
    for (r = 0; r < repeats; r++)
        model->rhs(t, x, params, xdot);
    out[0] = (now_seconds() - start) / (double)repeats;

    y = N_VNew_Serial((sunindextype)n, ctx);
    b = N_VNew_Serial((sunindextype)n, ctx);
    if (y == NULL || b == NULL) {
        rc = FBG_ERR_ALLOC;
        goto done;
    }
    memcpy(N_VGetArrayPointer(y), x, (size_t)n * sizeof(double));
    if (model->jacobian != NULL && run.linear_solver == FBG_LINSOL_DENSE_FD)
        run.linear_solver = FBG_LINSOL_DENSE; /* time the analytic Jacobian all the same */
    if (create_linear_solver(&run, y, ctx, &A, &LS) != 0 || SUNLinSolInitialize(LS) != 0) {
        rc = FBG_ERR_ALLOC;
        goto done;
    }
    if (model->jacobian != NULL) {
        start = now_seconds();
        for (r = 0; r < repeats; r++) {
            if (run.newton != NULL)
                evaluate_jacobian_values(&run, t, y);
            else
                fbg_cvode_jac(t, y, y, A, &run, y, y, y);
        }
        out[1] = (now_seconds() - start) / (double)repeats;
    } else {
        /* No analytic Jacobian: CVODE's difference quotients cost n right-hand sides. */
        out[1] = out[0] * n;
        SUNMatZero(A);
    }
    /* I - gamma J with a typical small gamma, factorized and solved. */
    start = now_seconds();
    for (r = 0; r < repeats; r++) {
        if (run.newton != NULL) { /* (the sparse solvers: M formed as in a simulation) */
            sunbooleantype jcur;
            fbg_cvode_linsys(t, y, y, A, SUNFALSE, &jcur, 1e-3, &run, y, y, y);
        } else {
            if (model->jacobian != NULL)
                fbg_cvode_jac(t, y, y, A, &run, y, y, y);
            SUNMatScaleAddI(-1e-3, A);
        }
        SUNLinSolSetup(LS, A);
    }
    out[2] = (now_seconds() - start) / (double)repeats - (model->jacobian != NULL ? out[1] : 0.0);
    N_VConst(1.0, b);
    start = now_seconds();
    for (r = 0; r < repeats; r++) {
        N_VConst(1.0, b);
        SUNLinSolSolve(LS, A, y, b, 0.0);
    }
    out[3] = (now_seconds() - start) / (double)repeats;

done:
    if (LS != NULL)
        SUNLinSolFree(LS);
    if (A != NULL)
        SUNMatDestroy(A);
    if (y != NULL)
        N_VDestroy(y);
    if (b != NULL)
        N_VDestroy(b);
    if (ctx != NULL)
        SUNContext_Free(&ctx);
    free(run.jx);
    free_newton_layout(run.newton);
    free(xdot);
    return rc;
}


/* ---------------------------------------------------------------- invariants */

/* How far row r exceeds the invariant's limit (<= 0: it holds; +inf: not finite). */
static double invariant_excess(const fbg_invariant *inv, const double *y, int r, int n_outputs)
{
    const double *row = y + (size_t)r * n_outputs;
    double value = row[inv->value], excess;
    if (inv->kind == 0) {
        double tol = row[inv->tol];
        excess = fabs(value - y[inv->value]) - tol;  /* y[...] is row 0: the first value */
        if (!isfinite(value) || !isfinite(tol))
            return INFINITY;
    } else {
        excess = -value;
        if (!isfinite(value))
            return INFINITY;
    }
    return excess;
}

int fbg_check_invariants(const fbg_invariant *invariants, int n_invariants, const double *y,
                         int n_rows, int n_outputs, int *count, int *first, int *worst, double *excess)
{
    int violated = 0;
    for (int k = 0; k < n_invariants; k++) {
        count[k] = 0;
        first[k] = worst[k] = -1;
        excess[k] = 0.0;
        for (int r = 0; r < n_rows; r++) {
            double e = invariant_excess(&invariants[k], y, r, n_outputs);
            if (e <= 0.0)
                continue;
            if (count[k]++ == 0)
                first[k] = r;
            if (worst[k] < 0 || e > excess[k]) {
                worst[k] = r;
                excess[k] = e;
            }
        }
        violated += count[k] > 0;
    }
    return violated;
}
