/* fbg_model_api.h -- the C API of a model library compiled by fingerbg_compiler.
 *
 * `fingerbg compile MODEL -o DIR` writes DIR/lib<model>.so (the model), the runtime library it
 * links (libfbgrt-<key>.so, found beside it through its $ORIGIN run path), this header,
 * fbg_runtime.h (the types) and <model>.h (the model's sizes and names, as comments).  A C program
 * needs neither Python nor the compiler:
 *
 *     #include "<model>.h"                                (includes this header)
 *     fbgm_instance *m = fbgm_new(fbgm_model_defaults);   NULL: out of memory
 *     fbgm_set_param(m, fbgm_find_param("k"), 55.0);      the other parameters keep their defaults
 *     fbgm_set_initial(m, 1, 0.1);                        the others start from the model's initial values
 *     double t[3] = {0, 0.5, 1}, x[3 * FBGM_N_STATES], y[3 * FBGM_N_OUTPUTS];
 *     if (fbgm_run(m, 0.0, t, 3, x, y) != 0) fprintf(stderr, "%s\n", fbgm_error(m));
 *     fbgm_free(m);
 *
 *     cc prog.c -IDIR -LDIR -l<model> -Wl,-rpath,DIR -lm -o prog     (-lm: the defaults in <model>.h)
 *
 * Sizes and names come from the library itself (fbgm_n_states(), fbgm_state_name(i), ...);
 * <model>.h also #defines them as FBGM_N_STATES etc.  Row i of x_out holds the states at
 * t_out[i] (x_out[i * n_states + j]), row i of y_out the outputs.  The results are those of
 * Model.simulate() with the same parameters, initial state and settings.
 *
 * Several instances (of one model or of several models loaded with dlopen) may run at once in
 * different threads; one instance is used by one thread at a time.  Nothing is global.
 *
 * Return codes: 0 on success; FBG_ERR_* (fbg_runtime.h) or a CVODE flag (-1..-99) on failure,
 * with fbgm_error() saying what went wrong; fbgm_last_stats() then holds the solver's counters
 * and how far the run got (stats->n_written rows of x_out and y_out are valid).
 */
#ifndef FBG_MODEL_API_H
#define FBG_MODEL_API_H

#include "fbg_runtime.h"

/* The version of this API and of fbg_settings: a library refuses settings of a version it does
 * not know (FBG_ERR_BAD_INPUT), and reads only the first `size` bytes of them. */
#define FBGM_API_VERSION 1

/* Solver settings, filled with the defaults of Model.simulate() by fbgm_default_settings(). */
typedef struct fbg_settings {
    unsigned int size;        /* sizeof(fbg_settings) as the caller compiled it */
    unsigned int version;     /* FBGM_API_VERSION */
    double rtol;              /* relative tolerance (default 1e-6) */
    double atol;              /* absolute tolerance, one for every state (default 1e-8) */
    long max_steps;           /* internal steps between two output times (default 10000) */
    double h_init;            /* first step, 0: CVODE's choice */
    double h_max;             /* largest step, 0: unlimited */
    int max_order;            /* BDF order 1..5, 0: 5 */
    int linear_solver;        /* FBG_LINSOL_* (default FBG_LINSOL_AUTO) */
    long max_events_per_interval; /* chatter guard (default 10000) */
    /* A progress callback at output times, off while NULL (fbg_progress_fn in fbg_runtime.h):
     * called after an output row is written once progress_interval seconds of wall-clock time
     * have passed since the last call (or the start), and at the last output time if it has
     * been called before; a nonzero return stops the run with FBG_ERR_INTERRUPTED, the rows
     * written so far kept (fbgm_last_stats(m)->n_written).
     * These take the places of the first reserved fields of the first version's settings. */
    fbg_progress_fn progress;
    void *progress_user;      /* its first argument */
    /* Tabulated inputs (fbg_input_table, fbg_runtime.h), off while NULL: one table per input of
     * the model (n_inputs == FBGM_N_INPUTS; a table with n == 0 keeps that input's value), the
     * arrays alive through each fbgm_run.  Without tables an input keeps its value among the
     * parameters: the inputs are the last FBGM_N_INPUTS of them (fbgm_set_param sets a constant).
     * These two take the places of the first reserved pointer and the first reserved integer. */
    const fbg_input_table *inputs;
    /* Reserved for what later versions of the runtime add, each off while zero: invariant
     * checks on the output rows.  Set them to zero (fbgm_default_settings does). */
    void *reserved_pointers[2];
    /* Forward sensitivities, off while n_sens is 0 (the last reserved fields of the first version's
     * settings; the model library must be compiled with them: `fingerbg compile --sensitivities`).
     * Sensitivity k is the partial derivative by parameter sens_params[k]: the other parameters,
     * defaults that read it included, are held at their values.  At output time i the run writes
     * d x_j / d p into sens_x_out[(i * n_sens + k) * n_states + j] and d y_j / d p into
     * sens_y_out[(i * n_sens + k) * n_outputs + j].  A state set with fbgm_set_initial has initial
     * sensitivity 0; the others start from d x0 / d p. */
    const int *sens_params;
    double *sens_x_out;
    double *sens_y_out;
    double progress_interval; /* seconds (>= 0) between two calls of progress */
    /* CVODE's Newton-matrix setups and stability-limit detection (fbg_options in fbg_runtime.h, docs/
     * design.md "Solver settings"), 0 the default of each.  With n_inputs, sens_method and n_sens they
     * took the places of the first reserved real and of the four reserved integers, one integer more
     * than there were: the struct grew by one long, which `size` tells a library. */
    double delta_gamma_max;   /* a new setup when gamma changed by more than this fraction (0: 0.3) */
    double reserved_reals[2];
    long n_inputs;            /* the number of tables at inputs */
    long lsetup_frequency;    /* a new setup at least every this many steps (0: 20) */
    long stability_limit_detection; /* 1 on, -1 off, 0 the default (off) */
    long sens_method;         /* FBG_SENS_STAGGERED (0, default) or FBG_SENS_SIMULTANEOUS */
    long n_sens;
} fbg_settings;

typedef struct fbgm_instance fbgm_instance;

/* Sizes and names (NULL for an index out of range); fbgm_find_*: the index of a name, or -1. */
int fbgm_n_states(void);
int fbgm_n_params(void);
int fbgm_n_outputs(void);
int fbgm_n_inputs(void);      /* the last fbgm_n_inputs() of the fbgm_n_params() parameters are the inputs */
const char *fbgm_state_name(int i);
const char *fbgm_param_name(int i);
const char *fbgm_output_name(int i);
int fbgm_find_state(const char *name);
int fbgm_find_param(const char *name);
int fbgm_find_output(const char *name);

/* Writes into p the default of each parameter not given (given[i] == 0), in index order.  <model>.h
 * defines fbgm_model_defaults, the model file's defaults (kept out of the library: a new default
 * needs no new library). */
typedef void (*fbgm_defaults_fn)(const unsigned char *given, double *p);

/* An instance: the parameters at `defaults` (NULL: none, every parameter must then be set), the
 * model's own initial state, default settings.  NULL when out of memory. */
fbgm_instance *fbgm_new(fbgm_defaults_fn defaults);
void fbgm_free(fbgm_instance *m);

/* Set parameter i: a default written as an expression of other parameters follows them, unless it
 * was set itself.  fbgm_get_param: the value a run would use now (NAN for a bad index). */
int fbgm_set_param(fbgm_instance *m, int i, double value);
double fbgm_get_param(fbgm_instance *m, int i);
/* Set the initial value of state i (the others follow the parameters, as the model says). */
int fbgm_set_initial(fbgm_instance *m, int i, double value);
void fbgm_default_settings(fbg_settings *s);
int fbgm_set_settings(fbgm_instance *m, const fbg_settings *s);

/* Integrate from t0 and write the states and outputs at t_out[0 .. n_out-1] (non-decreasing,
 * >= t0) into the caller's x_out (n_out * n_states) and y_out (n_out * n_outputs). */
int fbgm_run(fbgm_instance *m, double t0, const double *t_out, int n_out, double *x_out, double *y_out);
/* What the last call said: its error text ("ok" after a success), and the solver's statistics. */
const char *fbgm_error(const fbgm_instance *m);
const fbg_stats *fbgm_last_stats(const fbgm_instance *m);

/* ---- between a generated model and the runtime (not needed by programs) -------------------- */

/* What a generated model tells the runtime's instance functions about itself. */
typedef struct fbg_model_api {
    const fbg_model *model;
    const char *const *state_names, *const *param_names, *const *output_names;
    void (*initial)(const double *p, double *x0);
} fbg_model_api;

fbgm_instance *fbg_instance_new(const fbg_model_api *api, fbgm_defaults_fn defaults);
void fbg_instance_free(fbgm_instance *m);
int fbg_instance_find(const char *const *names, int n, const char *name);
int fbg_instance_set_param(fbgm_instance *m, int i, double value);
double fbg_instance_get_param(fbgm_instance *m, int i);
int fbg_instance_set_initial(fbgm_instance *m, int i, double value);
void fbg_instance_default_settings(fbg_settings *s);
int fbg_instance_set_settings(fbgm_instance *m, const fbg_settings *s);
int fbg_instance_run(fbgm_instance *m, double t0, const double *t_out, int n_out, double *x_out, double *y_out);
const char *fbg_instance_error(const fbgm_instance *m);
const fbg_stats *fbg_instance_stats(const fbgm_instance *m);

#endif
