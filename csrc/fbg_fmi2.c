/* fbg_fmi2.c -- the FMI 2.0 interface of a model exported by fingerbg_compiler/fmu.py.
 *
 * Compiled into the FMU's binary together with the generated model (model.c, whose fbgm_*
 * functions it calls) and linked to the runtime library (libfbgrt-*.so beside it, through the
 * $ORIGIN run path), which links SUNDIALS.  FMU_MODEL_HEADER names the model's header
 * (templates/model.h.j2: fbgm_model_defaults); the FMI 2 headers come from FMPy.
 *
 * Value references: the states 0 .. n-1, their derivatives n .. 2n-1, the parameters from 2n, the
 * outputs after them (fmu.py writes the same numbering into modelDescription.xml).  The model's
 * top-level inputs are the last FBGM_N_INPUTS of the parameters (causality "input" in the model
 * description): fmi2SetReal sets them like a parameter, and they hold that value until the next
 * call (over a whole communication step in Co-Simulation).
 *
 * Model Exchange: the modes of the switching surfaces are frozen between events, as in the
 * runtime; the event indicators are the surfaces (fbgm_roots).  At an event every surface takes
 * the side the trajectory moves to, by the runtime's probe (settle_mode in fbg_runtime.c, which is
 * static there: the same two explicit Euler steps are made here).
 * Co-Simulation: fmi2DoStep runs the runtime's CVODE integration (fbgm_run) over the step, from the
 * current state, with the default settings of Model.simulate().
 * Nothing is global: every fmi2Component owns its buffers.
 */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"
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
#define VR_DER N_STATES
#define VR_PARAM (2 * N_STATES)
#define VR_OUTPUT (2 * N_STATES + N_PARAMS)
#define VR_END (2 * N_STATES + N_PARAMS + N_OUTPUTS)
#define AT_LEAST_ONE(n) ((n) > 0 ? (n) : 1)

typedef struct fmu {
    fmi2CallbackFunctions cb;
    char name[128];
    fmi2Type kind;
    int logging;
    int initialized;             /* fmi2ExitInitializationMode was called */
    fbgm_instance *api;          /* the parameters (a default that reads others follows them) */
    const fbg_model *model;
    double t;
    double x[AT_LEAST_ONE(N_STATES)];
    unsigned char x_set[AT_LEAST_ONE(N_STATES)];  /* before initialization: set by fmi2SetReal */
    double *p;                   /* n_params values, then the modes of the n_modes surfaces */
    double *g, *probe_x, *probe_f, *probe_g;  /* n_modes, n, n, n_modes */
    double xdot[AT_LEAST_ONE(N_STATES)];
    double y[AT_LEAST_ONE(N_OUTPUTS)];
} fmu;

/* Log a message.  It goes as the logger's format itself, its '%' doubled: loggers that cannot
 * read C varargs (FMPy's, a ctypes callback) print the format as it is. */
static void say(fmu *c, fmi2Status status, const char *category, const char *fmt, ...)
{
    char text[512], escaped[1024];
    size_t i, j;
    va_list ap;
    if (c->cb.logger == NULL || (status == fmi2OK && !c->logging))
        return;
    va_start(ap, fmt);
    vsnprintf(text, sizeof text, fmt, ap);
    va_end(ap);
    for (i = j = 0; text[i] != '\0' && j + 2 < sizeof escaped; i++) {
        if (text[i] == '%')
            escaped[j++] = '%';
        escaped[j++] = text[i];
    }
    escaped[j] = '\0';
    c->cb.logger(c->cb.componentEnvironment, c->name, status, category, escaped);
}

/* The parameters as the instance holds them now (defaults of those not set follow the others). */
static void refresh_params(fmu *c)
{
    for (int i = 0; i < N_PARAMS; i++)
        c->p[i] = fbgm_get_param(c->api, i);
}

/* Before initialization, a state not set follows the parameters, as the model's initial value says. */
static void refresh_initial(fmu *c)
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

/* The runtime's probe for surface k at (t, x) (fbg_settle_mode): 0 (mode set), 1 (sliding), < 0. */
static int settle_mode(fmu *c, int k)
{
    return fbg_settle_mode(c->model, c->p, k, c->t, c->x, c->probe_x, c->probe_f, c->probe_g);
}

/* Settle the surfaces: all of them at an event (`all`), else those on which the state sits
 * (|g| <= 1e-14, as the runtime at t0); away from a surface the probe gives the sign of g. */
static fmi2Status settle_modes(fmu *c, int all)
{
    int nm = c->model->n_modes;
    if (nm == 0)
        return fmi2OK;
    if (fbgm_roots(c->t, c->x, c->p, c->g) != 0) {
        say(c, fmi2Error, "logStatusError", "the switching surfaces could not be evaluated at t = %.15g", c->t);
        return fmi2Error;
    }
    for (int k = 0; k < nm; k++) {
        int rc;
        if (!all && fabs(c->g[k]) > 1e-14)
            continue;
        rc = settle_mode(c, k);
        if (rc < 0) {
            say(c, fmi2Error, "logStatusError", "the model could not be evaluated at the switch at t = %.15g", c->t);
            return fmi2Error;
        }
        if (rc == 1) {
            say(c, fmi2Error, "logStatusError", "sliding on switching surface %d at t = %.15g: neither side of "
                "the switch is consistent, so the law chatters; smooth this law (argument smooth = width)", k, c->t);
            return fmi2Error;
        }
    }
    return fmi2OK;
}

/* The modes from the live conditions at (t, x), then settled where the state is on a surface. */
static fmi2Status init_modes(fmu *c)
{
    if (c->model->n_modes == 0)
        return fmi2OK;
    if (fbgm_init_modes(c->t, c->x, c->p, c->p + N_PARAMS) != 0) {
        say(c, fmi2Error, "logStatusError", "the switching conditions could not be evaluated at t = %.15g", c->t);
        return fmi2Error;
    }
    return settle_modes(c, 0);
}

static void free_fmu(fmu *c)
{
    if (c == NULL)
        return;
    fbgm_free(c->api);
    free(c->p);
    free(c->g);
    free(c->probe_x);
    free(c->probe_f);
    free(c->probe_g);
    free(c);
}

/* ---- common functions --------------------------------------------------------------------- */

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn)
{
    fmu *c = (fmu *)calloc(1, sizeof(fmu));
    int nm;
    (void)fmuResourceLocation;
    (void)visible;
    if (c == NULL || functions == NULL)
        return (free(c), NULL);
    c->cb = *functions;
    snprintf(c->name, sizeof c->name, "%s", instanceName ? instanceName : "fmu");
    c->kind = fmuType;
    c->logging = loggingOn;
    if (fmuGUID == NULL || strcmp(fmuGUID, FMU_GUID) != 0) {
        say(c, fmi2Error, "logStatusError", "wrong GUID %s: this FMU is %s", fmuGUID ? fmuGUID : "(none)", FMU_GUID);
        free(c);
        return NULL;
    }
    c->model = fbgm_descriptor();
    nm = c->model->n_modes;
    c->api = fbgm_new(fbgm_model_defaults);
    c->p = (double *)calloc((size_t)AT_LEAST_ONE(N_PARAMS + nm), sizeof(double));
    c->g = (double *)calloc((size_t)AT_LEAST_ONE(nm), sizeof(double));
    c->probe_g = (double *)calloc((size_t)AT_LEAST_ONE(nm), sizeof(double));
    c->probe_x = (double *)calloc((size_t)AT_LEAST_ONE(N_STATES), sizeof(double));
    c->probe_f = (double *)calloc((size_t)AT_LEAST_ONE(N_STATES), sizeof(double));
    if (c->api == NULL || c->p == NULL || c->g == NULL || c->probe_g == NULL || c->probe_x == NULL
        || c->probe_f == NULL) {
        say(c, fmi2Error, "logStatusError", "out of memory");
        free_fmu(c);
        return NULL;
    }
    refresh_initial(c);
    return c;
}

void fmi2FreeInstance(fmi2Component c) { free_fmu((fmu *)c); }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t n, const fmi2String categories[])
{
    (void)n;
    (void)categories;
    ((fmu *)c)->logging = loggingOn;
    return fmi2OK;
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime)
{
    fmu *m = (fmu *)c;
    (void)stopTimeDefined;
    (void)stopTime;
    m->t = startTime;
    if (toleranceDefined && m->kind == fmi2CoSimulation && tolerance > 0) {
        fbg_settings s;
        fbgm_default_settings(&s);
        s.rtol = tolerance;
        fbgm_set_settings(m->api, &s);
    }
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) { (void)c; return fmi2OK; }

fmi2Status fmi2ExitInitializationMode(fmi2Component c)
{
    fmu *m = (fmu *)c;
    refresh_initial(m);
    m->initialized = 1;
    return init_modes(m);
}

fmi2Status fmi2Terminate(fmi2Component c) { (void)c; return fmi2OK; }

fmi2Status fmi2Reset(fmi2Component c)
{
    fmu *m = (fmu *)c;
    fbgm_instance *fresh = fbgm_new(fbgm_model_defaults);
    if (fresh == NULL)
        return fmi2Error;
    fbgm_free(m->api);
    m->api = fresh;
    m->initialized = 0;
    m->t = 0.0;
    memset(m->x_set, 0, sizeof m->x_set);
    refresh_initial(m);
    return fmi2OK;
}

/* ---- values -------------------------------------------------------------------------------- */

static int bad_reference(fmu *m, fmi2ValueReference r)
{
    if (r < VR_END)
        return 0;
    say(m, fmi2Error, "logStatusError", "no variable has value reference %u", (unsigned)r);
    return 1;
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[])
{
    fmu *m = (fmu *)c;
    size_t i;
    refresh_initial(m);
    refresh_params(m);
    if (fbgm_rhs(m->t, m->x, m->p, m->xdot) != 0 || fbgm_outputs(m->t, m->x, m->p, m->y) != 0) {
        say(m, fmi2Error, "logStatusError", "the model could not be evaluated at t = %.15g", m->t);
        return fmi2Error;
    }
    for (i = 0; i < nvr; i++) {
        fmi2ValueReference r = vr[i];
        if (bad_reference(m, r))
            return fmi2Error;
        value[i] = r < VR_DER ? m->x[r] : r < VR_PARAM ? m->xdot[r - VR_DER]
                 : r < VR_OUTPUT ? m->p[r - VR_PARAM] : m->y[r - VR_OUTPUT];
    }
    return fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[])
{
    fmu *m = (fmu *)c;
    for (size_t i = 0; i < nvr; i++) {
        fmi2ValueReference r = vr[i];
        if (bad_reference(m, r))
            return fmi2Error;
        if (r < VR_DER) {
            m->x[r] = value[i];
            m->x_set[r] = 1;
        } else if (r >= VR_PARAM && r < VR_OUTPUT) {
            fbgm_set_param(m->api, (int)(r - VR_PARAM), value[i]);
        } else {
            say(m, fmi2Error, "logStatusError", "variable %u (a derivative or an output) cannot be set", (unsigned)r);
            return fmi2Error;
        }
    }
    refresh_params(m);
    return fmi2OK;
}

static fmi2Status no_variables(fmi2Component c, size_t nvr, const char *type)
{
    if (nvr == 0)
        return fmi2OK;
    say((fmu *)c, fmi2Error, "logStatusError", "the model has no %s variables", type);
    return fmi2Error;
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[])
{ (void)vr; (void)value; return no_variables(c, nvr, "Integer"); }
fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[])
{ (void)vr; (void)value; return no_variables(c, nvr, "Boolean"); }
fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2String value[])
{ (void)vr; (void)value; return no_variables(c, nvr, "String"); }
fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[])
{ (void)vr; (void)value; return no_variables(c, nvr, "Integer"); }
fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[])
{ (void)vr; (void)value; return no_variables(c, nvr, "Boolean"); }
fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[])
{ (void)vr; (void)value; return no_variables(c, nvr, "String"); }

/* ---- not supported (canGetAndSetFMUstate, canSerializeFMUstate and
 * providesDirectionalDerivative are false in modelDescription.xml) ---------------------------- */

static fmi2Status unsupported(fmi2Component c, const char *what)
{
    say((fmu *)c, fmi2Error, "logStatusError", "%s is not supported by this FMU", what);
    return fmi2Error;
}

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *s) { (void)s; return unsupported(c, "fmi2GetFMUstate"); }
fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate s) { (void)s; return unsupported(c, "fmi2SetFMUstate"); }
fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *s) { (void)s; return unsupported(c, "fmi2FreeFMUstate"); }
fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate s, size_t *n)
{ (void)s; (void)n; return unsupported(c, "fmi2SerializedFMUstateSize"); }
fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate s, fmi2Byte b[], size_t n)
{ (void)s; (void)b; (void)n; return unsupported(c, "fmi2SerializeFMUstate"); }
fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte b[], size_t n, fmi2FMUstate *s)
{ (void)s; (void)b; (void)n; return unsupported(c, "fmi2DeSerializeFMUstate"); }
fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference u[], size_t nu,
                                        const fmi2ValueReference z[], size_t nz, const fmi2Real dv[], fmi2Real dz[])
{ (void)u; (void)nu; (void)z; (void)nz; (void)dv; (void)dz; return unsupported(c, "fmi2GetDirectionalDerivative"); }

/* ---- Model Exchange ------------------------------------------------------------------------ */

fmi2Status fmi2EnterEventMode(fmi2Component c) { (void)c; return fmi2OK; }

fmi2Status fmi2NewDiscreteStates(fmi2Component c, fmi2EventInfo *info)
{
    fmu *m = (fmu *)c;
    info->newDiscreteStatesNeeded = fmi2False;
    info->terminateSimulation = fmi2False;
    info->nominalsOfContinuousStatesChanged = fmi2False;
    info->valuesOfContinuousStatesChanged = fmi2False;
    info->nextEventTimeDefined = fmi2False;
    info->nextEventTime = 0.0;
    return settle_modes(m, 1);
}

fmi2Status fmi2EnterContinuousTimeMode(fmi2Component c) { (void)c; return fmi2OK; }

fmi2Status fmi2CompletedIntegratorStep(fmi2Component c, fmi2Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi2Boolean *enterEventMode, fmi2Boolean *terminateSimulation)
{
    (void)c;
    (void)noSetFMUStatePriorToCurrentPoint;
    *enterEventMode = fmi2False;
    *terminateSimulation = fmi2False;
    return fmi2OK;
}

fmi2Status fmi2SetTime(fmi2Component c, fmi2Real time) { ((fmu *)c)->t = time; return fmi2OK; }

fmi2Status fmi2SetContinuousStates(fmi2Component c, const fmi2Real x[], size_t nx)
{
    fmu *m = (fmu *)c;
    if (nx != N_STATES)
        return unsupported(c, "a number of states other than the model's");
    memcpy(m->x, x, nx * sizeof(double));
    return fmi2OK;
}

fmi2Status fmi2GetDerivatives(fmi2Component c, fmi2Real derivatives[], size_t nx)
{
    fmu *m = (fmu *)c;
    if (nx != N_STATES)
        return unsupported(c, "a number of states other than the model's");
    if (N_STATES > 0 && fbgm_rhs(m->t, m->x, m->p, derivatives) != 0) {
        say(m, fmi2Error, "logStatusError", "the right-hand side could not be evaluated at t = %.15g", m->t);
        return fmi2Error;
    }
    return fmi2OK;
}

fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real eventIndicators[], size_t ni)
{
    fmu *m = (fmu *)c;
    if ((int)ni != m->model->n_modes)
        return unsupported(c, "a number of event indicators other than the model's");
    if (ni > 0 && fbgm_roots(m->t, m->x, m->p, eventIndicators) != 0) {
        say(m, fmi2Error, "logStatusError", "the switching surfaces could not be evaluated at t = %.15g", m->t);
        return fmi2Error;
    }
    return fmi2OK;
}

fmi2Status fmi2GetContinuousStates(fmi2Component c, fmi2Real x[], size_t nx)
{
    fmu *m = (fmu *)c;
    refresh_initial(m);
    memcpy(x, m->x, nx * sizeof(double));
    return fmi2OK;
}

fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component c, fmi2Real x_nominal[], size_t nx)
{
    (void)c;
    for (size_t j = 0; j < nx; j++)
        x_nominal[j] = 1.0;
    return fmi2OK;
}

/* ---- Co-Simulation ------------------------------------------------------------------------- */

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[])
{ (void)vr; (void)order; (void)value; return no_variables(c, nvr, "input"); }
fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[])
{ (void)vr; (void)order; (void)value; return nvr == 0 ? fmi2OK : unsupported(c, "fmi2GetRealOutputDerivatives"); }

/* One communication step: CVODE from the current state over [t, t + h] (modes set afresh at t). */
fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint, fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint)
{
    fmu *m = (fmu *)c;
    double t_end = currentCommunicationPoint + communicationStepSize, x_end[AT_LEAST_ONE(N_STATES)];
    int rc;
    (void)noSetFMUStatePriorToCurrentPoint;
    if (communicationStepSize <= 0)
        return fmi2OK;
    for (int j = 0; j < N_STATES; j++)
        fbgm_set_initial(m->api, j, m->x[j]);
    rc = fbgm_run(m->api, currentCommunicationPoint, &t_end, 1, x_end, m->y);
    if (rc != 0) {
        say(m, fmi2Error, "logStatusError", "the step from t = %.15g failed: %s", currentCommunicationPoint,
            fbgm_error(m->api));
        return fmi2Error;
    }
    memcpy(m->x, x_end, sizeof(double) * N_STATES);
    m->t = t_end;
    return init_modes(m); /* the modes at t_end, which the outputs of fmi2GetReal read */
}

fmi2Status fmi2CancelStep(fmi2Component c) { return unsupported(c, "fmi2CancelStep"); }

static fmi2Status no_status(fmi2Component c)
{
    return unsupported(c, "asynchronous stepping (fmi2Get*Status)");
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value)
{ (void)s; (void)value; return no_status(c); }
fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value)
{
    if (s == fmi2LastSuccessfulTime) {
        *value = ((fmu *)c)->t;
        return fmi2OK;
    }
    return no_status(c);
}
fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value)
{ (void)s; (void)value; return no_status(c); }
fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value)
{ (void)s; (void)value; return no_status(c); }
fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value)
{ (void)s; (void)value; return no_status(c); }
