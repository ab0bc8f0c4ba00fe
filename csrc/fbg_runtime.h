/* fbg_runtime.h -- the hand-written C runtime of fingerbg_compiler.
 *
 * A generated model supplies an fbg_model descriptor (sizes and function
 * pointers); fbg_simulate() runs the whole CVODE integration loop in C and
 * writes the states and outputs at the requested times into caller-owned
 * arrays.  There is no global or static mutable state: every call creates its
 * own SUNContext, vectors, matrix and solver, or takes them from a workspace
 * of its caller (fbg_simulate_in), so several models and several threads can
 * simulate at once.
 *
 * Builds against SUNDIALS 6.x and 7.x (see the version macros in the .c).
 */
#ifndef FBG_RUNTIME_H
#define FBG_RUNTIME_H

/* Right-hand side: xdot = f(t, x, p).  Returns 0 on success, a positive
 * value for a recoverable failure (e.g. a non-finite value; CVODE retries
 * with a smaller step) and a negative value for an unrecoverable one. */
typedef int (*fbg_rhs_fn)(double t, const double *x, const double *p,
                          double *xdot);
/* Outputs: y = g(t, x, p).  Same return convention. */
typedef int (*fbg_outputs_fn)(double t, const double *x, const double *p,
                              double *y);

/* Analytic Jacobian df/dx: writes its nonzeros, in compressed-column (CSC)
 * order given by jac_colptr / jac_rowind, into jx[0 .. jac_nnz-1]. */
typedef int (*fbg_jacobian_fn)(double t, const double *x, const double *p,
                               double *jx);

/* Exact switching: g[k] = root function k, with the modes frozen in p[n_params + k]
 * (1.0 or 0.0); init_modes writes the modes' values at (t, x) from the live conditions. */
typedef int (*fbg_roots_fn)(double t, const double *x, const double *p, double *g);
typedef int (*fbg_modes_fn)(double t, const double *x, const double *p, double *modes);
/* Surfaces of time alone: for the j-th of timed_surfaces, g and its first three time derivatives
 * into d[4 j .. 4 j + 3] (p: the parameters followed by the modes). */
typedef int (*fbg_timed_fn)(double t, const double *p, double *d);

/* A sparse derivative of the model, for forward sensitivities (fbg_model.dfdp ...): `values` writes
 * its nnz nonzeros in compressed-column order, the pattern in colptr (n_cols + 1 entries) and
 * rowind (nnz).  values == NULL: not generated (the library was compiled without sensitivities). */
typedef struct fbg_derivative {
    fbg_jacobian_fn values;
    int nnz;
    const int *colptr;
    const int *rowind;
} fbg_derivative;

/* The generated sparse LU of CVODE's Newton matrix M = I - gamma J (fingerbg_compiler/sparselu.py):
 * `factor` factors M's nonzeros m[0 .. m_nnz-1] (pattern m_colptr/m_rowind: J's and the whole
 * diagonal) into lu[0 .. lu_nnz-1] with the pivots on the diagonal in an order fixed at compile time,
 * and returns -1, or the number of the first pivot u with |u| < tol * (the largest magnitude below
 * it in its column), or not finite and nonzero (the runtime then factors that matrix with KLU); `solve` solves M x = b in place with those factors.  jac_to_m: where
 * J's k-th nonzero sits among M's (NULL: M's pattern is J's).  factor == NULL: not generated. */
typedef int (*fbg_lu_factor_fn)(const double *m, double *lu, double tol);
typedef void (*fbg_lu_solve_fn)(const double *lu, double *b);
typedef struct fbg_sparse_lu {
    fbg_lu_factor_fn factor;
    fbg_lu_solve_fn solve;
    int lu_nnz;
    int m_nnz;
    const int *m_colptr;
    const int *m_rowind;
    const int *jac_to_m;
    int straight_line;  /* 1: written out as straight-line code (small factorisations), 0: an op list */
} fbg_sparse_lu;

typedef struct fbg_model {
    int n_states;
    int n_params;
    int n_outputs;
    fbg_rhs_fn rhs;
    fbg_outputs_fn outputs;
    fbg_jacobian_fn jacobian;   /* NULL: no analytic Jacobian */
    int jac_nnz;
    const int *jac_colptr;      /* n_states + 1 column pointers */
    const int *jac_rowind;      /* jac_nnz row indices */
    int n_modes;                /* switching surfaces; 0: the model is smooth */
    fbg_roots_fn roots;
    fbg_modes_fn init_modes;
    /* Surfaces that depend on time alone, and not linearly (a PWM carrier, sign(sin(w t))): CVODE
     * would miss two crossings inside one step, so the runtime scans them ahead of it (0: none). */
    int n_timed;
    const int *timed_surfaces;  /* their indices among the n_modes surfaces */
    fbg_timed_fn timed_derivatives;
    /* Forward sensitivities (fingerbg_compiler/sensitivity.py; all zero in a library compiled
     * without them).  p below is the parameters and inputs followed by the modes, as everywhere. */
    fbg_derivative dfdp;    /* df/dp:         n_states  x n_params */
    fbg_derivative dx0dp;   /* dx0/dp:        n_states  x n_params (t and x unused) */
    fbg_derivative dydxp;   /* dy/d[x, p]:    n_outputs x (n_states + n_params) */
    fbg_derivative dgdxpt;  /* dg/d[x, p, t]: n_modes   x (n_states + n_params + 1) */
    /* Top-level inputs: the last n_inputs of the n_params values of p.  The runtime writes them
     * from fbg_options.inputs before every evaluation (fbg_inputs.c); without tables they keep the
     * values in params (their defaults, or constants set by the caller). */
    int n_inputs;
    fbg_sparse_lu lu;  /* the generated sparse LU (FBG_LINSOL_LU); all zero: none */
} fbg_model;

/* The table of one input (fbg_options.inputs[j]): n breakpoints t[0] < t[1] < ... < t[n-1] (finite,
 * strictly increasing) and values v[0 .. n-1] (finite).  Between breakpoints the input is linear
 * (FBG_INPUT_LINEAR) or holds v[k] on [t[k], t[k+1]) (FBG_INPUT_HOLD, zero-order hold); before
 * t[0] it is v[0], after t[n-1] it is v[n-1].  n == 0: no table, the input keeps its value in
 * params.  The integrator is stopped and restarted at every breakpoint inside the run, so that no
 * step spans a jump or a kink. */
typedef struct fbg_input_table {
    int n;
    int interpolation;  /* FBG_INPUT_LINEAR or FBG_INPUT_HOLD */
    const double *t;
    const double *v;
} fbg_input_table;

#define FBG_INPUT_LINEAR 0
#define FBG_INPUT_HOLD 1

/* Linear solvers (fbg_options.linear_solver). */
#define FBG_LINSOL_AUTO 0      /* by size, density, bandwidth and the generated LU (choose_linear_solver in the .c) */
#define FBG_LINSOL_DENSE_FD 1  /* dense, CVODE's difference-quotient Jacobian */
#define FBG_LINSOL_DENSE 2     /* dense, analytic Jacobian */
#define FBG_LINSOL_KLU 3       /* sparse KLU, analytic Jacobian */
#define FBG_LINSOL_BAND 4      /* band, analytic Jacobian; half-bandwidths from jac_colptr/jac_rowind */
#define FBG_LINSOL_LU 5        /* the model's generated sparse LU (fbg_model.lu), KLU where a pivot fails */

/* A progress callback (fbg_options.progress): the time of the output row just written, the last
 * output time and the integrator steps so far.  Called after an output row once progress_interval
 * seconds have passed since the last call (or the start), and at the last output time if it has
 * been called before.  A nonzero return stops the run with FBG_ERR_INTERRUPTED, the rows written
 * so far kept. */
typedef int (*fbg_progress_fn)(void *user, double t, double t_end, long steps);

/* Forward sensitivities (fbg_options.sensitivity; CVODES).  Sensitivity k is the derivative along
 * the direction directions[k * n_params ...] of parameter space (a unit vector for the partial
 * derivative by one parameter; with the derivatives of the defaults that follow it, the total
 * one).  The runtime integrates ds_k/dt = df/dx s_k + df/dp v_k from s_k(t0) = s0[k * n_states ...]
 * and writes, at output time i, ds_k into xs_out[(i * n_sens + k) * n_states ...] and
 * dy/dtheta_k = dy/dx s_k + dy/dp v_k into ys_out[(i * n_sens + k) * n_outputs ...].  At a switch
 * the sensitivities take the jump (f- - f+) dtau/dtheta_k of the crossed surface (fbg_runtime.c). */
#define FBG_SENS_STAGGERED 0     /* CV_STAGGERED: the sensitivities corrected after the states */
#define FBG_SENS_SIMULTANEOUS 1  /* CV_SIMULTANEOUS: states and sensitivities in one Newton system */
typedef struct fbg_sensitivity {
    int n_sens;
    const double *directions;  /* n_sens x n_params */
    const double *s0;          /* n_sens x n_states: ds_k at t0 */
    const double *scale;       /* n_sens typical magnitudes of theta_k (CVODES' pbar: the sensitivities'
                                * absolute tolerances are the states' divided by them); NULL: 1 */
    int method;                /* FBG_SENS_* */
    int no_error_control;      /* nonzero: the sensitivities stay out of the local error test */
    double *xs_out;            /* n_out x n_sens x n_states */
    double *ys_out;            /* n_out x n_sens x n_outputs (may be NULL without outputs) */
} fbg_sensitivity;

/* An invariant of the model, checked on the output rows (ModelInfo.invariants).  kind 0:
 * output `value` stays within output `tol` of its first row's value; kind 1: output `value`
 * is >= 0. */
typedef struct fbg_invariant {
    int kind;
    int value;  /* index among the outputs */
    int tol;    /* index among the outputs (kind 0), or -1 */
} fbg_invariant;

typedef struct fbg_options {
    double rtol;          /* scalar relative tolerance */
    const double *atol;   /* absolute tolerance: n_atol == 1 (scalar) or n_states */
    int n_atol;
    long max_steps;       /* maximum internal steps between two output times */
    double h_init;        /* first step size, 0 = CVODE's choice */
    double h_max;         /* maximum step size, 0 = unlimited */
    int max_order;        /* BDF order limit 1..5, 0 = default (5) */
    int linear_solver;    /* FBG_LINSOL_*; the one used is reported in stats */
    double *event_times;  /* optional buffers for up to max_events events: */
    int *event_surfaces;  /* time and surface (k >= 0: g_k rose through 0, -k-1: fell) */
    int max_events;
    long max_events_per_interval;  /* chatter guard: more events between two output times stop the
                                    * run with FBG_ERR_CHATTER; 0 = default 10000 */
    int profile;          /* nonzero: time the RHS and Jacobian callbacks (stats.time_*) */
    fbg_progress_fn progress;  /* optional (NULL: none): called after an output row is written, */
    void *progress_user;       /* with this first argument, when progress_interval seconds of */
    double progress_interval;  /* wall-clock time (CLOCK_MONOTONIC) passed since the last call */
    const fbg_sensitivity *sensitivity;  /* forward sensitivities, NULL: none */
    const fbg_input_table *inputs;  /* model->n_inputs tables, or NULL: the inputs keep their values in params */
    /* How often CVODE sets its Newton matrix up again, and BDF's stability-limit detection (docs/
     * design.md, "Solver settings"); 0 is CVODE's default for each: */
    double delta_gamma_max;    /* when gamma changed by more than this fraction (default 0.3) */
    long lsetup_frequency;     /* or at least every this many steps (default 20) */
    int stability_limit_detection; /* 1 on, -1 off, 0 the default (off) */
    /* Invariant-driven refinement (fbg_runtime.c, "Invariant-driven refinement"), off while
     * max_refinements is 0: after each output interval the runtime checks the `constant` invariants
     * (kind 0) among these on the rows it wrote; one whose drift over the interval overspends the
     * interval's share of its tolerance has the interval integrated again from its start, with the
     * tolerances multiplied by refine_factor (0: 0.1) at each of up to max_refinements attempts.
     * Not with sensitivities, nor with surfaces of time alone (refused with FBG_ERR_BAD_INPUT). */
    const fbg_invariant *invariants;
    int n_invariants;
    int max_refinements;
    double refine_factor;
} fbg_options;

typedef struct fbg_stats {
    long steps;
    long rhs_evals;          /* by the integrator, including finite-difference Jacobians */
    long jac_evals;
    long err_test_fails;
    long nonlin_iters;
    long nonlin_conv_fails;
    long lin_rhs_evals;      /* RHS evaluations spent on difference-quotient Jacobians */
    int linear_solver;       /* FBG_LINSOL_* actually used */
    int band_upper;          /* half-bandwidths of the Jacobian's pattern: entry (i, j) only */
    int band_lower;          /* for -band_lower <= j - i <= band_upper (-1: no analytic Jacobian) */
    long n_events;           /* switching events (all, also those not stored) */
    int last_surface;        /* the surface of the last event (-1: none) */
    int unresolved_surface;  /* a surface of time alone whose crossings the scan could not follow */
    double unresolved_t;     /* (from this time on; -1: none) */
    int last_order;
    double last_step;
    double t_reached;        /* last time for which output was written */
    double t_solver;         /* time the integrator itself reached (on failure: where it stopped) */
    int n_written;           /* number of output rows written */
    int rhs_fail_code;       /* the model function's last nonzero return (e.g. 100 + k: loop k diverged) */
    long lin_setups;         /* linear solver setups (matrix factorizations) */
    double time_total;       /* seconds in fbg_simulate (with options.profile) */
    double time_rhs;         /* ... of which in the right-hand side */
    double time_jac;         /* ... and in the analytic Jacobian */
    int flag;                /* 0 on success, else an FBG_ERR_* or CVODE flag */
    char flag_name[64];      /* e.g. "CV_TOO_MUCH_WORK" */
    char message[512];       /* human-readable cause */
    /* Forward sensitivities (fbg_options.sensitivity) */
    long sens_rhs_evals;     /* calls of the sensitivity right-hand side */
    long sens_err_test_fails;
    long sens_jumps;         /* switches at which the sensitivities took a jump */
    long sens_grazing;       /* switches crossed tangentially (dg/dt = 0): no jump could be formed */
    double sens_grazing_t;   /* the first of those (-1: none) */
    int sens_grazing_surface;
    long lu_fallbacks;       /* FBG_LINSOL_LU: setups whose static pivots failed, factored by KLU */
    /* Invariant-driven refinement (fbg_options.max_refinements) */
    long refinements;        /* output intervals integrated again (each attempt counts) */
    long refined_intervals;  /* output intervals integrated again at least once */
    long refine_unresolved;  /* of those, the ones still over their share after the last attempt */
    double refine_tightest;  /* the smallest factor applied to the tolerances (1: none) */
} fbg_stats;

/* Runtime errors that are not CVODE flags (CVODE's own flags are negative
 * numbers in -1..-99; these sit below them). */
#define FBG_OK 0
#define FBG_ERR_BAD_INPUT    -1001  /* non-finite or inconsistent argument */
#define FBG_ERR_ALLOC        -1002  /* a SUNDIALS object could not be created */
#define FBG_ERR_OUTPUTS      -1003  /* the outputs function failed */
#define FBG_ERR_INITIAL_RHS  -1004  /* the RHS failed or was non-finite at t0 */
#define FBG_ERR_CHATTER      -1005  /* too many switching events in one output interval */
#define FBG_ERR_INTERRUPTED  -1006  /* the progress callback asked to stop */

/* The mode of switching surface k at (t, x) that the trajectory moves to (see fbg_runtime.c):
 * p holds the parameters followed by the modes, and mode k is set in it; probe_x and probe_f
 * have n_states entries, g_probe n_modes.  Returns 0 (set), 1 (neither side is consistent: a
 * sliding mode) or < 0 (the model could not be evaluated).  The runtime and the FMUs use it. */
int fbg_settle_mode(const fbg_model *model, double *p, int k, double t, const double *x, double *probe_x,
                    double *probe_f, double *g_probe);

/* Solve the n x n system A u = b in place (A row-major, overwritten by its LU factors; b
 * becomes u), by Gaussian elimination with partial pivoting.  Generated code calls it for
 * algebraic loops.  Returns 0, or 1 if A is singular or the result is not finite. */
int fbg_linear_solve(int n, double *A, double *b);

/* Microbenchmarks for Model.profile(): seconds per call of the right-hand side, the
 * analytic Jacobian (0 if none), one linear-solver setup (factorization of I - gamma J) and
 * one solve, with the given solver, at (t, x); `repeats` calls each.  Returns 0 or an
 * FBG_ERR_* code. */
int fbg_profile_kernels(const fbg_model *model, const double *params, double t, const double *x,
                        int linear_solver, long repeats, double out[4]);

/* Check each invariant on the n_rows output rows y[r*n_outputs ...]: for invariant k,
 * count[k] rows violate it (a non-finite value counts), first[k] and worst[k] are the rows
 * of its first and its largest violation (-1 if none), excess[k] by how much the worst
 * exceeds its limit.  Returns the number of invariants violated. */
int fbg_check_invariants(const fbg_invariant *invariants, int n_invariants, const double *y,
                         int n_rows, int n_outputs, int *count, int *first, int *worst, double *excess);

/* Integrate from t0 (state x0) and write, for each t_out[i] (increasing,
 * >= t0), the states into x_out[i*n_states ...] and the outputs into
 * y_out[i*n_outputs ...].  Returns stats->flag. */
int fbg_simulate(const fbg_model *model, const double *params,
                 const double *x0, double t0,
                 const double *t_out, int n_out,
                 const fbg_options *options,
                 double *x_out, double *y_out, fbg_stats *stats);

/* A workspace keeps the SUNDIALS objects of a run (context, vectors, matrix, linear solver, CVODE
 * memory) for the next run: a run of the same model with the same linear solver restarts them
 * instead of creating them again, with the same results.  One workspace serves one thread at a
 * time (give each thread its own).  fbg_workspace_new returns NULL when out of memory. */
typedef struct fbg_workspace fbg_workspace;
fbg_workspace *fbg_workspace_new(void);
void fbg_workspace_free(fbg_workspace *workspace);

/* fbg_simulate with the objects of `workspace` (NULL: its own, freed at the end). */
int fbg_simulate_in(fbg_workspace *workspace, const fbg_model *model, const double *params,
                    const double *x0, double t0, const double *t_out, int n_out,
                    const fbg_options *options, double *x_out, double *y_out, fbg_stats *stats);

#endif
