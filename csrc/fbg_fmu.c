/* fbg_fmu.c -- the model glue of an exported FMU (fbg_fmu.h), for its FMI 2 and FMI 3 layers.
 *
 * Compiled into the FMU's binary together with the generated model (model.c, whose fbgm_*
 * functions it calls; generated with the sensitivities' derivatives, for dy/dx) and one FMI
 * layer, and linked to the
 * runtime library (libfbgrt-*.so beside it, through the $ORIGIN run path), which links SUNDIALS.
 * FMU_MODEL_HEADER names the model's header (templates/model.h.j2: the sizes and
 * fbgm_model_defaults); FMU_GUID is the token of modelDescription.xml.
 *
 * Model Exchange: the modes of the switching surfaces are frozen between events, as in the
 * runtime; the event indicators are the surfaces (fbgm_roots).  At an event every surface takes
 * the side the trajectory moves to, by the runtime's probe (fbg_settle_mode, fbg_runtime.h).
 * Co-Simulation: a step runs the runtime's CVODE integration (fbgm_run) over it, from the current
 * state, with the default settings of Model.simulate().
 * Directional derivatives: the descriptor's sparse Jacobian df/dx (`jacobian`), the inputs'
 * columns of df/dp (`dfdp`: df/du) and of the output derivatives dy/d[x, p] (`dydxp`: dy/dx and
 * dy/du), times the seed.  The top-level inputs are the last FBGM_N_INPUTS parameter slots: set
 * like parameters, they hold their value until set again.
 * Nothing is global: every instance owns its buffers.
 */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fbg_fmu.h"
#include FMU_MODEL_HEADER

/* The generated model's own entry points (declared for Python in templates/cdef.h.j2). */
int fbgm_rhs(double t, const double *x, const double *p, double *xdot);
int fbgm_outputs(double t, const double *x, const double *p, double *y);
void fbgm_initial(const double *p, double *x0);
int fbgm_roots(double t, const double *x, const double *p, double *g);
int fbgm_init_modes(double t, const double *x, const double *p, double *m);
const fbg_model *fbgm_descriptor(void);

#define N_STATES FBGM_N_STATES
#define N_PARAMS FBGM_N_PARAMS
#define N_OUTPUTS FBGM_N_OUTPUTS
#define N_INPUTS FBGM_N_INPUTS   /* the last N_INPUTS of the N_PARAMS parameter slots */
#define VR_DER N_STATES
#define VR_PARAM (2 * N_STATES)
#define VR_INPUT (2 * N_STATES + N_PARAMS - N_INPUTS)
#define VR_OUTPUT (2 * N_STATES + N_PARAMS)
#define VR_INDICATOR (2 * N_STATES + N_PARAMS + N_OUTPUTS)
#define VR_TIME(c) (VR_INDICATOR + (unsigned)(c)->model->n_modes)
#define AT_LEAST_ONE(n) ((n) > 0 ? (n) : 1)

struct fbg_fmu {
    fbg_fmu_logger log;
    void *env;
    int logging;
    int co_simulation;
    int initialized;             /* the initialization was left: the state is the importer's */
    fbgm_instance *api;          /* the parameters (a default that reads others follows them) */
    const fbg_model *model;
    double t;
    double x[AT_LEAST_ONE(N_STATES)];
    unsigned char x_set[AT_LEAST_ONE(N_STATES)];  /* before initialization: set by the importer */
    double *p;                   /* n_params values, then the modes of the n_modes surfaces */
    double *g, *probe_x, *probe_f, *probe_g;  /* n_modes, n, n, n_modes */
    double xdot[AT_LEAST_ONE(N_STATES)];
    double y[AT_LEAST_ONE(N_OUTPUTS)];
    /* directional derivatives: the seed as a direction of the states and the inputs, df and dy
     * along it, and the values of df/dx (jac_nnz), df/dp (dfdp.nnz) and dy/d[x, p] (dydxp.nnz) */
    double dx[AT_LEAST_ONE(N_STATES)], du[AT_LEAST_ONE(N_INPUTS)];
    double df[AT_LEAST_ONE(N_STATES)], dy[AT_LEAST_ONE(N_OUTPUTS)];
    double *jx, *jp, *jy;
};

static void say(fbg_fmu *c, int error, const char *fmt, va_list ap)
{
    char text[512];
    if (c->log == NULL || (!error && !c->logging))
        return;
    vsnprintf(text, sizeof text, fmt, ap);
    c->log(c->env, error, error ? "logStatusError" : "logEvents", text);
}

int fbg_fmu_log_error(fbg_fmu *c, const char *fmt, ...)
{
    va_list ap;
    va_start(ap, fmt);
    say(c, 1, fmt, ap);
    va_end(ap);
    return 1;
}

int fbg_fmu_unsupported(fbg_fmu *c, const char *what)
{
    return fbg_fmu_log_error(c, "%s is not supported by this FMU", what);
}

int fbg_fmu_no_variables(fbg_fmu *c, size_t n, const char *type)
{
    return n == 0 ? 0 : fbg_fmu_log_error(c, "the model has no %s variables", type);
}

/* The parameters as the instance holds them now (defaults of those not set follow the others). */
static void refresh_params(fbg_fmu *c)
{
    for (int i = 0; i < N_PARAMS; i++)
        c->p[i] = fbgm_get_param(c->api, i);
}

/* Before initialization, a state not set follows the parameters, as the model's initial value says. */
static void refresh_initial(fbg_fmu *c)
{
    double x0[AT_LEAST_ONE(N_STATES)];
    if (c->initialized)
        return;
    refresh_params(c);
    fbgm_initial(c->p, x0);
    for (int j = 0; j < N_STATES; j++)
        if (!c->x_set[j])
            c->x[j] = x0[j];
}

/* Settle the surfaces: all of them at an event (`all`), else those on which the state sits
 * (|g| <= 1e-14, as the runtime at t0); away from a surface the probe gives the sign of g. */
static int settle_modes(fbg_fmu *c, int all)
{
    int nm = c->model->n_modes;
    if (nm == 0)
        return 0;
    if (fbgm_roots(c->t, c->x, c->p, c->g) != 0)
        return fbg_fmu_log_error(c, "the switching surfaces could not be evaluated at t = %.15g", c->t);
    for (int k = 0; k < nm; k++) {
        int rc;
        if (!all && fabs(c->g[k]) > 1e-14)
            continue;
        rc = fbg_settle_mode(c->model, c->p, k, c->t, c->x, c->probe_x, c->probe_f, c->probe_g);
        if (rc < 0)
            return fbg_fmu_log_error(c, "the model could not be evaluated at the switch at t = %.15g", c->t);
        if (rc == 1)
            return fbg_fmu_log_error(c, "sliding on switching surface %d at t = %.15g: neither side of the switch "
                                     "is consistent, so the law chatters; smooth this law (argument smooth = width)",
                                     k, c->t);
    }
    return 0;
}

/* The modes from the live conditions at (t, x), then settled where the state is on a surface. */
static int init_modes(fbg_fmu *c)
{
    if (c->model->n_modes == 0)
        return 0;
    if (fbgm_init_modes(c->t, c->x, c->p, c->p + N_PARAMS) != 0)
        return fbg_fmu_log_error(c, "the switching conditions could not be evaluated at t = %.15g", c->t);
    return settle_modes(c, 0);
}

void fbg_fmu_free(fbg_fmu *c)
{
    if (c == NULL)
        return;
    fbgm_free(c->api);
    free(c->p);
    free(c->g);
    free(c->probe_x);
    free(c->probe_f);
    free(c->probe_g);
    free(c->jx);
    free(c->jp);
    free(c->jy);
    free(c);
}

static double *zeros(int n) { return (double *)calloc((size_t)AT_LEAST_ONE(n), sizeof(double)); }

fbg_fmu *fbg_fmu_new(const char *token, int co_simulation, fbg_fmu_logger log, void *env, int logging)
{
    fbg_fmu *c = (fbg_fmu *)calloc(1, sizeof(fbg_fmu));
    int nm;
    if (c == NULL)
        return NULL;
    c->log = log;
    c->env = env;
    c->logging = logging;
    c->co_simulation = co_simulation;
    if (token == NULL || strcmp(token, FMU_GUID) != 0) {
        fbg_fmu_log_error(c, "wrong GUID %s: this FMU is %s", token ? token : "(none)", FMU_GUID);
        free(c);
        return NULL;
    }
    c->model = fbgm_descriptor();
    nm = c->model->n_modes;
    c->api = fbgm_new(fbgm_model_defaults);
    c->p = zeros(N_PARAMS + nm);
    c->g = zeros(nm);
    c->probe_g = zeros(nm);
    c->probe_x = zeros(N_STATES);
    c->probe_f = zeros(N_STATES);
    c->jx = zeros(c->model->jac_nnz);
    c->jp = zeros(c->model->dfdp.nnz);
    c->jy = zeros(c->model->dydxp.nnz);
    if (c->api == NULL || c->p == NULL || c->g == NULL || c->probe_g == NULL || c->probe_x == NULL
        || c->probe_f == NULL || c->jx == NULL || c->jp == NULL || c->jy == NULL) {
        fbg_fmu_log_error(c, "out of memory");
        fbg_fmu_free(c);
        return NULL;
    }
    refresh_initial(c);
    return c;
}

void fbg_fmu_set_logging(fbg_fmu *c, int logging) { c->logging = logging; }

void fbg_fmu_setup(fbg_fmu *c, double start_time, int tolerance_defined, double tolerance)
{
    c->t = start_time;
    if (tolerance_defined && c->co_simulation && tolerance > 0) {
        fbg_settings s;
        fbgm_default_settings(&s);
        s.rtol = tolerance;
        fbgm_set_settings(c->api, &s);
    }
}

int fbg_fmu_exit_initialization(fbg_fmu *c)
{
    refresh_initial(c);
    c->initialized = 1;
    return init_modes(c);
}

int fbg_fmu_reset(fbg_fmu *c)
{
    fbgm_instance *fresh = fbgm_new(fbgm_model_defaults);
    if (fresh == NULL)
        return fbg_fmu_log_error(c, "out of memory");
    fbgm_free(c->api);
    c->api = fresh;
    c->initialized = 0;
    c->t = 0.0;
    memset(c->x_set, 0, sizeof c->x_set);
    memset(c->p, 0, sizeof(double) * (size_t)AT_LEAST_ONE(N_PARAMS + c->model->n_modes));
    refresh_initial(c);
    return 0;
}

/* ---- values -------------------------------------------------------------------------------- */

static int bad_reference(fbg_fmu *c, unsigned int r)
{
    return r <= VR_TIME(c) ? 0 : fbg_fmu_log_error(c, "no variable has value reference %u", r);
}

/* The derivatives and outputs at the current point (and the event indicators if `indicators`). */
static int evaluate(fbg_fmu *c, int indicators)
{
    refresh_initial(c);
    refresh_params(c);
    if (fbgm_rhs(c->t, c->x, c->p, c->xdot) != 0 || fbgm_outputs(c->t, c->x, c->p, c->y) != 0
        || (indicators && c->model->n_modes > 0 && fbgm_roots(c->t, c->x, c->p, c->g) != 0))
        return fbg_fmu_log_error(c, "the model could not be evaluated at t = %.15g", c->t);
    return 0;
}

int fbg_fmu_get_reals(fbg_fmu *c, const unsigned int vr[], size_t n, double values[])
{
    int indicators = 0;
    for (size_t i = 0; i < n; i++) {
        if (bad_reference(c, vr[i]))
            return 1;
        indicators |= vr[i] >= VR_INDICATOR && vr[i] < VR_TIME(c);
    }
    if (evaluate(c, indicators))
        return 1;
    for (size_t i = 0; i < n; i++) {
        unsigned int r = vr[i];
        values[i] = r < VR_DER ? c->x[r] : r < VR_PARAM ? c->xdot[r - VR_DER] : r < VR_OUTPUT ? c->p[r - VR_PARAM]
                  : r < VR_INDICATOR ? c->y[r - VR_OUTPUT] : r < VR_TIME(c) ? c->g[r - VR_INDICATOR] : c->t;
    }
    return 0;
}

int fbg_fmu_set_reals(fbg_fmu *c, const unsigned int vr[], size_t n, const double values[])
{
    for (size_t i = 0; i < n; i++) {
        unsigned int r = vr[i];
        if (bad_reference(c, r))
            return 1;
        if (r < VR_DER) {
            c->x[r] = values[i];
            c->x_set[r] = 1;
        } else if (r >= VR_PARAM && r < VR_OUTPUT) {
            fbgm_set_param(c->api, (int)(r - VR_PARAM), values[i]);
        } else {
            return fbg_fmu_log_error(c, "variable %u (a derivative, an output, an event indicator or time) "
                                     "cannot be set", r);
        }
    }
    refresh_params(c);
    return 0;
}

/* y += J[:, first .. first + n - 1] v for the CSC matrix (colptr, rowind, values) and the vector v
 * of n entries: the states' or the inputs' columns of a derivative. */
static void csc_times(const int *colptr, const int *rowind, const double *values, int first, int n, const double *v,
                      double *y)
{
    for (int j = 0; j < n; j++)
        if (v[j] != 0.0)
            for (int k = colptr[first + j]; k < colptr[first + j + 1]; k++)
                y[rowind[k]] += values[k] * v[j];
}

/* The seed as a direction in the states (dx) and the inputs (du). */
static int seed_direction(fbg_fmu *c, const unsigned int knowns[], size_t n_knowns, const double seed[])
{
    memset(c->dx, 0, sizeof c->dx);
    memset(c->du, 0, sizeof c->du);
    for (size_t i = 0; i < n_knowns; i++) {
        unsigned int r = knowns[i];
        if (r < VR_DER)
            c->dx[r] += seed[i];
        else if (r >= VR_INPUT && r < VR_OUTPUT)
            c->du[r - VR_INPUT] += seed[i];
        else
            return fbg_fmu_log_error(c, "directional derivatives are taken with respect to the states and the "
                                     "inputs: value reference %u is neither", r);
    }
    return 0;
}

/* df = df/dx dx + df/du du. */
static int derivatives_along(fbg_fmu *c)
{
    const fbg_derivative *dfdp = &c->model->dfdp;
    memset(c->df, 0, sizeof c->df);
    if (c->model->jacobian == NULL || c->model->jacobian(c->t, c->x, c->p, c->jx) != 0)
        return fbg_fmu_log_error(c, "the Jacobian could not be evaluated at t = %.15g", c->t);
    csc_times(c->model->jac_colptr, c->model->jac_rowind, c->jx, 0, N_STATES, c->dx, c->df);
    if (N_INPUTS > 0) {
        if (dfdp->values == NULL || dfdp->values(c->t, c->x, c->p, c->jp) != 0)
            return fbg_fmu_log_error(c, "df/du could not be evaluated at t = %.15g", c->t);
        csc_times(dfdp->colptr, dfdp->rowind, c->jp, N_PARAMS - N_INPUTS, N_INPUTS, c->du, c->df);
    }
    return 0;
}

/* dy = dy/dx dx + dy/du du, from dy/d[x, p]. */
static int outputs_along(fbg_fmu *c)
{
    const fbg_derivative *dy = &c->model->dydxp;
    memset(c->dy, 0, sizeof c->dy);
    if (dy->values == NULL || dy->values(c->t, c->x, c->p, c->jy) != 0)
        return fbg_fmu_log_error(c, "the output Jacobian could not be evaluated at t = %.15g", c->t);
    csc_times(dy->colptr, dy->rowind, c->jy, 0, N_STATES, c->dx, c->dy);
    csc_times(dy->colptr, dy->rowind, c->jy, N_STATES + N_PARAMS - N_INPUTS, N_INPUTS, c->du, c->dy);
    return 0;
}

int fbg_fmu_directional_derivative(fbg_fmu *c, const unsigned int unknowns[], size_t n_unknowns,
                                   const unsigned int knowns[], size_t n_knowns, const double seed[],
                                   double sensitivity[])
{
    int need_f = 0, need_y = 0;
    for (size_t i = 0; i < n_unknowns; i++) {
        unsigned int r = unknowns[i];
        if (r >= VR_PARAM && (r < VR_OUTPUT || r >= VR_INDICATOR))
            return fbg_fmu_log_error(c, "the directional derivative of value reference %u is not available: "
                                     "only those of the derivatives, the outputs and the states are", r);
        need_f |= r >= VR_DER && r < VR_PARAM;
        need_y |= r >= VR_OUTPUT;
    }
    if (seed_direction(c, knowns, n_knowns, seed))
        return 1;
    refresh_initial(c);
    refresh_params(c);
    if ((need_f && derivatives_along(c)) || (need_y && outputs_along(c)))
        return 1;
    for (size_t i = 0; i < n_unknowns; i++) {
        unsigned int r = unknowns[i];
        sensitivity[i] = r < VR_DER ? c->dx[r] : r < VR_PARAM ? c->df[r - VR_DER] : c->dy[r - VR_OUTPUT];
    }
    return 0;
}

/* ---- Model Exchange ------------------------------------------------------------------------ */

size_t fbg_fmu_n_states(const fbg_fmu *c) { (void)c; return N_STATES; }
size_t fbg_fmu_n_event_indicators(const fbg_fmu *c) { return (size_t)c->model->n_modes; }
void fbg_fmu_set_time(fbg_fmu *c, double t) { c->t = t; }
double fbg_fmu_time(const fbg_fmu *c) { return c->t; }

static int wrong_size(fbg_fmu *c, size_t n, size_t expected, const char *what)
{
    return n == expected ? 0 : fbg_fmu_log_error(c, "%zu %s given, the model has %zu", n, what, expected);
}

int fbg_fmu_set_states(fbg_fmu *c, const double x[], size_t n)
{
    if (wrong_size(c, n, N_STATES, "states"))
        return 1;
    memcpy(c->x, x, n * sizeof(double));
    return 0;
}

int fbg_fmu_get_states(fbg_fmu *c, double x[], size_t n)
{
    if (wrong_size(c, n, N_STATES, "states"))
        return 1;
    refresh_initial(c);
    memcpy(x, c->x, n * sizeof(double));
    return 0;
}

int fbg_fmu_get_derivatives(fbg_fmu *c, double xdot[], size_t n)
{
    if (wrong_size(c, n, N_STATES, "derivatives"))
        return 1;
    if (N_STATES > 0 && fbgm_rhs(c->t, c->x, c->p, xdot) != 0)
        return fbg_fmu_log_error(c, "the right-hand side could not be evaluated at t = %.15g", c->t);
    return 0;
}

int fbg_fmu_get_event_indicators(fbg_fmu *c, double g[], size_t n)
{
    if (wrong_size(c, n, (size_t)c->model->n_modes, "event indicators"))
        return 1;
    if (n > 0 && fbgm_roots(c->t, c->x, c->p, g) != 0)
        return fbg_fmu_log_error(c, "the switching surfaces could not be evaluated at t = %.15g", c->t);
    return 0;
}

int fbg_fmu_get_nominals(fbg_fmu *c, double nominals[], size_t n)
{
    if (wrong_size(c, n, N_STATES, "nominals"))
        return 1;
    for (size_t j = 0; j < n; j++)
        nominals[j] = 1.0;
    return 0;
}

int fbg_fmu_event_update(fbg_fmu *c) { return settle_modes(c, 1); }

/* ---- Co-Simulation ------------------------------------------------------------------------- */

/* CVODE from the current state over [t, t + h], the modes set afresh at t as at a start. */
int fbg_fmu_do_step(fbg_fmu *c, double t, double h, double *t_reached)
{
    double t_end = t + h, x_end[AT_LEAST_ONE(N_STATES)];
    *t_reached = c->t;
    if (h <= 0)
        return 0;
    for (int j = 0; j < N_STATES; j++)
        fbgm_set_initial(c->api, j, c->x[j]);
    if (fbgm_run(c->api, t, &t_end, 1, x_end, c->y) != 0)
        return fbg_fmu_log_error(c, "the step from t = %.15g failed: %s", t, fbgm_error(c->api));
    memcpy(c->x, x_end, sizeof(double) * N_STATES);
    c->t = *t_reached = t_end;
    return init_modes(c); /* the modes at t_end, which the outputs read */
}
