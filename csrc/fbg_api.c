/* fbg_api.c -- the instances of the model C API (fbg_model_api.h), in the runtime library.
 *
 * A generated model exports the fbgm_* functions of fbg_model_api.h as one-line calls of these,
 * with its fbg_model_api.  An instance owns its parameters, initial state, settings, last
 * statistics and error text; nothing is global, so instances may run in several threads.
 */
#include "fbg_model_api.h"

#include <math.h>
#include <stddef.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

struct fbgm_instance {
    const fbg_model_api *api;
    fbgm_defaults_fn defaults; /* NULL: none (every parameter is set by the caller) */
    double *params;           /* n_params values; the defaults of those not given are refreshed per run */
    unsigned char *given;     /* per parameter: set by fbgm_set_param */
    double *initial;          /* n_states values set by fbgm_set_initial ... */
    unsigned char *initial_given; /* ... where this is nonzero */
    double *x0;               /* scratch: the initial state of a run */
    fbg_settings settings;
    fbg_stats stats;          /* of the last run, with its error text */
    fbg_workspace *workspace; /* the solver's objects, kept from one run to the next (NULL: none yet) */
};

static size_t at_least_one(int n)
{
    return n > 0 ? (size_t)n : 1;
}

static void say(fbgm_instance *m, int flag, const char *name, const char *text, int index)
{
    memset(&m->stats, 0, sizeof m->stats);
    m->stats.flag = flag;
    snprintf(m->stats.flag_name, sizeof m->stats.flag_name, "%s", name);
    snprintf(m->stats.message, sizeof m->stats.message, text, index);
}

static void refresh_defaults(fbgm_instance *m)
{
    if (m->defaults != NULL)
        m->defaults(m->given, m->params);
}

void fbg_instance_default_settings(fbg_settings *s)
{
    memset(s, 0, sizeof *s);
    s->size = (unsigned int)sizeof *s;
    s->version = FBGM_API_VERSION;
    s->rtol = 1e-6;
    s->atol = 1e-8;
    s->max_steps = 10000;
    s->linear_solver = FBG_LINSOL_AUTO;
    s->max_events_per_interval = 10000;
}

fbgm_instance *fbg_instance_new(const fbg_model_api *api, fbgm_defaults_fn defaults)
{
    const fbg_model *model = api->model;
    fbgm_instance *m = calloc(1, sizeof *m);
    if (m == NULL)
        return NULL;
    m->api = api;
    m->defaults = defaults;
    m->params = calloc(at_least_one(model->n_params), sizeof(double));
    m->given = calloc(at_least_one(model->n_params), 1);
    m->initial = calloc(at_least_one(model->n_states), sizeof(double));
    m->initial_given = calloc(at_least_one(model->n_states), 1);
    m->x0 = calloc(at_least_one(model->n_states), sizeof(double));
    if (m->params == NULL || m->given == NULL || m->initial == NULL || m->initial_given == NULL || m->x0 == NULL) {
        fbg_instance_free(m);
        return NULL;
    }
    for (int i = 0; i < model->n_params; i++)
        m->params[i] = NAN;  /* until set, when there are no defaults (a run names the parameter) */
    refresh_defaults(m);
    fbg_instance_default_settings(&m->settings);
    say(m, FBG_OK, "FBG_OK", "ok (nothing run yet)", 0);
    return m;
}

void fbg_instance_free(fbgm_instance *m)
{
    if (m == NULL)
        return;
    free(m->params);
    free(m->given);
    free(m->initial);
    free(m->initial_given);
    free(m->x0);
    fbg_workspace_free(m->workspace);
    free(m);
}

int fbg_instance_find(const char *const *names, int n, const char *name)
{
    if (name == NULL)
        return -1;
    for (int i = 0; i < n; i++)
        if (strcmp(names[i], name) == 0)
            return i;
    return -1;
}

int fbg_instance_set_param(fbgm_instance *m, int i, double value)
{
    if (i < 0 || i >= m->api->model->n_params) {
        say(m, FBG_ERR_BAD_INPUT, "FBG_ERR_BAD_INPUT", "fbgm_set_param: no parameter %d", i);
        return FBG_ERR_BAD_INPUT;
    }
    if (!isfinite(value)) {
        say(m, FBG_ERR_BAD_INPUT, "FBG_ERR_BAD_INPUT", "fbgm_set_param: the value of parameter %d is not finite", i);
        return FBG_ERR_BAD_INPUT;
    }
    m->params[i] = value;
    m->given[i] = 1;
    return FBG_OK;
}

double fbg_instance_get_param(fbgm_instance *m, int i)
{
    if (i < 0 || i >= m->api->model->n_params)
        return NAN;
    refresh_defaults(m);
    return m->params[i];
}

int fbg_instance_set_initial(fbgm_instance *m, int i, double value)
{
    if (i < 0 || i >= m->api->model->n_states) {
        say(m, FBG_ERR_BAD_INPUT, "FBG_ERR_BAD_INPUT", "fbgm_set_initial: no state %d", i);
        return FBG_ERR_BAD_INPUT;
    }
    if (!isfinite(value)) {
        say(m, FBG_ERR_BAD_INPUT, "FBG_ERR_BAD_INPUT", "fbgm_set_initial: the value of state %d is not finite", i);
        return FBG_ERR_BAD_INPUT;
    }
    m->initial[i] = value;
    m->initial_given[i] = 1;
    return FBG_OK;
}

static int check_sensitivity_settings(fbgm_instance *m, const fbg_settings *s)
{
    int n_params = m->api->model->n_params;
    if (s->n_sens == 0)
        return FBG_OK;
    if (s->n_sens < 0 || s->n_sens > 1000000 || s->sens_params == NULL || s->sens_x_out == NULL
        || (m->api->model->n_outputs > 0 && s->sens_y_out == NULL)) {
        say(m, FBG_ERR_BAD_INPUT, "FBG_ERR_BAD_INPUT", "fbgm_set_settings: n_sens = %d needs sens_params, "
            "sens_x_out and (with outputs) sens_y_out", (int)s->n_sens);
        return FBG_ERR_BAD_INPUT;
    }
    if (s->sens_method != FBG_SENS_STAGGERED && s->sens_method != FBG_SENS_SIMULTANEOUS) {
        say(m, FBG_ERR_BAD_INPUT, "FBG_ERR_BAD_INPUT", "fbgm_set_settings: sens_method = %d is not one of FBG_SENS_*",
            (int)s->sens_method);
        return FBG_ERR_BAD_INPUT;
    }
    for (long k = 0; k < s->n_sens; k++)
        if (s->sens_params[k] < 0 || s->sens_params[k] >= n_params) {
            say(m, FBG_ERR_BAD_INPUT, "FBG_ERR_BAD_INPUT", "fbgm_set_settings: sens_params holds %d, no parameter index",
                s->sens_params[k]);
            return FBG_ERR_BAD_INPUT;
        }
    return FBG_OK;
}

/* The settings of version 1 end with max_events_per_interval: a caller must give at least those. */
#define FBG_SETTINGS_V1_SIZE (offsetof(fbg_settings, max_events_per_interval) + sizeof(long))

int fbg_instance_set_settings(fbgm_instance *m, const fbg_settings *s)
{
    fbg_settings copy;
    size_t size;
    if (s == NULL || s->version != FBGM_API_VERSION || s->size < FBG_SETTINGS_V1_SIZE) {
        say(m, FBG_ERR_BAD_INPUT, "FBG_ERR_BAD_INPUT",
            "fbgm_set_settings: settings of an unknown version or size (fill them with fbgm_default_settings; "
            "this library knows version %d)", FBGM_API_VERSION);
        return FBG_ERR_BAD_INPUT;
    }
    fbg_instance_default_settings(&copy);
    size = s->size < sizeof copy ? s->size : sizeof copy;
    memcpy(&copy, s, size);
    for (int k = 0; k < 2; k++)
        if (copy.reserved_pointers[k] != NULL || copy.reserved_reals[k] != 0.0) {
            say(m, FBG_ERR_BAD_INPUT, "FBG_ERR_BAD_INPUT",
                "fbgm_set_settings: a reserved field is set, which version %d of the API does not know",
                FBGM_API_VERSION);
            return FBG_ERR_BAD_INPUT;
        }
    if (check_sensitivity_settings(m, &copy) != FBG_OK)
        return FBG_ERR_BAD_INPUT;
    if (copy.inputs != NULL && copy.n_inputs != m->api->model->n_inputs) {
        say(m, FBG_ERR_BAD_INPUT, "FBG_ERR_BAD_INPUT", "fbgm_set_settings: inputs needs one table per input of the "
            "model (n_inputs = %d)", m->api->model->n_inputs);
        return FBG_ERR_BAD_INPUT;
    }
    copy.size = (unsigned int)sizeof copy;
    m->settings = copy;
    return FBG_OK;
}

/* A run with the partial sensitivities of fbg_settings: unit directions, the initial ones the
 * columns of dx0/dp (0 for a state set with fbgm_set_initial), pbar the parameters' magnitudes. */
static int run_with_sensitivities(fbgm_instance *m, double t0, const double *t_out, int n_out, double *x_out,
                                  double *y_out, fbg_options *options)
{
    const fbg_model *model = m->api->model;
    const fbg_settings *s = &m->settings;
    int n = model->n_states, np = model->n_params, ns = (int)s->n_sens, rc;
    fbg_sensitivity sens;
    double *directions = calloc((size_t)ns * at_least_one(np), sizeof(double));
    double *s0 = calloc((size_t)ns * at_least_one(n), sizeof(double));
    double *scale = calloc((size_t)ns, sizeof(double));
    double *dx0 = calloc(at_least_one(model->dx0dp.nnz), sizeof(double));

    if (directions == NULL || s0 == NULL || scale == NULL || dx0 == NULL) {
        say(m, FBG_ERR_ALLOC, "FBG_ERR_ALLOC", "could not allocate the sensitivities of %d parameters", ns);
        rc = FBG_ERR_ALLOC;
        goto done;
    }
    if (model->dx0dp.values != NULL)
        model->dx0dp.values(t0, m->x0, m->params, dx0);
    for (int k = 0; k < ns; k++) {
        int j = s->sens_params[k];
        directions[(size_t)k * np + j] = 1.0;
        scale[k] = fabs(m->params[j]);
        if (model->dx0dp.values != NULL)
            for (int e = model->dx0dp.colptr[j]; e < model->dx0dp.colptr[j + 1]; e++)
                if (!m->initial_given[model->dx0dp.rowind[e]])
                    s0[(size_t)k * n + model->dx0dp.rowind[e]] = dx0[e];
    }
    memset(&sens, 0, sizeof sens);
    sens.n_sens = ns;
    sens.directions = directions;
    sens.s0 = s0;
    sens.scale = scale;
    sens.method = (int)s->sens_method;
    sens.xs_out = s->sens_x_out;
    sens.ys_out = s->sens_y_out;
    options->sensitivity = &sens;
    rc = fbg_simulate(model, m->params, m->x0, t0, t_out, n_out, options, x_out, y_out, &m->stats);
done:
    free(directions);
    free(s0);
    free(scale);
    free(dx0);
    return rc;
}

int fbg_instance_run(fbgm_instance *m, double t0, const double *t_out, int n_out, double *x_out, double *y_out)
{
    const fbg_model *model = m->api->model;
    const fbg_settings *s = &m->settings;
    fbg_options options;

    refresh_defaults(m);
    m->api->initial(m->params, m->x0);
    for (int i = 0; i < model->n_states; i++)
        if (m->initial_given[i])
            m->x0[i] = m->initial[i];
    memset(&options, 0, sizeof options);
    options.rtol = s->rtol;
    options.atol = &s->atol;
    options.n_atol = 1;
    options.max_steps = s->max_steps;
    options.h_init = s->h_init;
    options.h_max = s->h_max;
    options.max_order = s->max_order;
    options.linear_solver = s->linear_solver;
    options.max_events_per_interval = s->max_events_per_interval;
    options.progress = s->progress;
    options.progress_user = s->progress_user;
    options.progress_interval = s->progress_interval;
    options.inputs = s->inputs;
    options.delta_gamma_max = s->delta_gamma_max;
    options.lsetup_frequency = s->lsetup_frequency;
    options.stability_limit_detection = labs(s->stability_limit_detection) <= 1 ? (int)s->stability_limit_detection
                                                                                : 2; /* (refused by fbg_simulate) */
    if (s->n_sens > 0)
        return run_with_sensitivities(m, t0, t_out, n_out, x_out, y_out, &options);
    if (m->workspace == NULL)
        m->workspace = fbg_workspace_new(); /* (NULL, out of memory: the run makes its own objects) */
    return fbg_simulate_in(m->workspace, model, m->params, m->x0, t0, t_out, n_out, &options, x_out, y_out,
                           &m->stats);
}

const char *fbg_instance_error(const fbgm_instance *m)
{
    return m->stats.message;
}

const fbg_stats *fbg_instance_stats(const fbgm_instance *m)
{
    return &m->stats;
}
