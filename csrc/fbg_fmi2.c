/* fbg_fmi2.c -- the FMI 2.0 interface of a model exported by fingerbg_compiler/fmu.py.
 *
 * A thin layer over the model glue of fbg_fmu.c (fbg_fmu.h: value references, modes and events,
 * Co-Simulation steps, directional derivatives), which it shares with the FMI 3.0 layer
 * (fbg_fmi3.c): the fmi2 calls become fbg_fmu calls, their results fmi2Status.  The FMI 2 headers
 * come from FMPy.  Nothing is global: every fmi2Component owns its glue and callbacks.
 */
#include <stdio.h>
#include <stdlib.h>

#include "fmi2Functions.h"
#include "fbg_fmu.h"

typedef struct fmi2_instance {
    fbg_fmu *core;
    fmi2CallbackFunctions cb;
    char name[128];
} fmi2_instance;

#define CORE(c) (((fmi2_instance *)(c))->core)
#define STATUS(rc) ((rc) == 0 ? fmi2OK : fmi2Error)

/* The glue's messages go as the logger's format itself, their '%' doubled: loggers that cannot
 * read C varargs (FMPy's, a ctypes callback) print the format as it is. */
static void log_message(void *env, int error, const char *category, const char *message)
{
    fmi2_instance *c = (fmi2_instance *)env;
    char escaped[1024];
    size_t i, j;
    if (c->cb.logger == NULL)
        return;
    for (i = j = 0; message[i] != '\0' && j + 2 < sizeof escaped; i++) {
        if (message[i] == '%')
            escaped[j++] = '%';
        escaped[j++] = message[i];
    }
    escaped[j] = '\0';
    c->cb.logger(c->cb.componentEnvironment, c->name, error ? fmi2Error : fmi2OK, category, escaped);
}

/* ---- common functions --------------------------------------------------------------------- */

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn)
{
    fmi2_instance *c;
    (void)fmuResourceLocation;
    (void)visible;
    if (functions == NULL || (c = (fmi2_instance *)calloc(1, sizeof(fmi2_instance))) == NULL)
        return NULL;
    c->cb = *functions;
    snprintf(c->name, sizeof c->name, "%s", instanceName ? instanceName : "fmu");
    c->core = fbg_fmu_new(fmuGUID, fmuType == fmi2CoSimulation, log_message, c, loggingOn);
    if (c->core == NULL) {
        free(c);
        return NULL;
    }
    return c;
}

void fmi2FreeInstance(fmi2Component c)
{
    if (c == NULL)
        return;
    fbg_fmu_free(CORE(c));
    free(c);
}

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t n, const fmi2String categories[])
{
    (void)n;
    (void)categories;
    fbg_fmu_set_logging(CORE(c), loggingOn);
    return fmi2OK;
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime)
{
    (void)stopTimeDefined;
    (void)stopTime;
    fbg_fmu_setup(CORE(c), startTime, toleranceDefined, tolerance);
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) { (void)c; return fmi2OK; }
fmi2Status fmi2ExitInitializationMode(fmi2Component c) { return STATUS(fbg_fmu_exit_initialization(CORE(c))); }
fmi2Status fmi2Terminate(fmi2Component c) { (void)c; return fmi2OK; }
fmi2Status fmi2Reset(fmi2Component c) { return STATUS(fbg_fmu_reset(CORE(c))); }

/* ---- values -------------------------------------------------------------------------------- */

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[])
{
    return STATUS(fbg_fmu_get_reals(CORE(c), vr, nvr, value));
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[])
{
    return STATUS(fbg_fmu_set_reals(CORE(c), vr, nvr, value));
}

#define NO_VARIABLES(name, type, const_) \
    fmi2Status name(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const_ type value[]) \
    { (void)vr; (void)value; return STATUS(fbg_fmu_no_variables(CORE(c), nvr, #type)); }
NO_VARIABLES(fmi2GetInteger, fmi2Integer, )
NO_VARIABLES(fmi2GetBoolean, fmi2Boolean, )
NO_VARIABLES(fmi2GetString, fmi2String, )
NO_VARIABLES(fmi2SetInteger, fmi2Integer, const)
NO_VARIABLES(fmi2SetBoolean, fmi2Boolean, const)
NO_VARIABLES(fmi2SetString, fmi2String, const)

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[], size_t nUnknown,
                                        const fmi2ValueReference vKnown_ref[], size_t nKnown,
                                        const fmi2Real dvKnown[], fmi2Real dvUnknown[])
{
    return STATUS(fbg_fmu_directional_derivative(CORE(c), vUnknown_ref, nUnknown, vKnown_ref, nKnown, dvKnown,
                                                 dvUnknown));
}

/* ---- not supported (canGetAndSetFMUstate and canSerializeFMUstate are false) ---------------- */

#define UNSUPPORTED(c, what) STATUS(fbg_fmu_unsupported(CORE(c), what))

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *s) { (void)s; return UNSUPPORTED(c, "fmi2GetFMUstate"); }
fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate s) { (void)s; return UNSUPPORTED(c, "fmi2SetFMUstate"); }
fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *s) { (void)s; return UNSUPPORTED(c, "fmi2FreeFMUstate"); }
fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate s, size_t *n)
{ (void)s; (void)n; return UNSUPPORTED(c, "fmi2SerializedFMUstateSize"); }
fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate s, fmi2Byte b[], size_t n)
{ (void)s; (void)b; (void)n; return UNSUPPORTED(c, "fmi2SerializeFMUstate"); }
fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte b[], size_t n, fmi2FMUstate *s)
{ (void)s; (void)b; (void)n; return UNSUPPORTED(c, "fmi2DeSerializeFMUstate"); }

/* ---- Model Exchange ------------------------------------------------------------------------ */

fmi2Status fmi2EnterEventMode(fmi2Component c) { (void)c; return fmi2OK; }

fmi2Status fmi2NewDiscreteStates(fmi2Component c, fmi2EventInfo *info)
{
    info->newDiscreteStatesNeeded = fmi2False;
    info->terminateSimulation = fmi2False;
    info->nominalsOfContinuousStatesChanged = fmi2False;
    info->valuesOfContinuousStatesChanged = fmi2False;
    info->nextEventTimeDefined = fmi2False;
    info->nextEventTime = 0.0;
    return STATUS(fbg_fmu_event_update(CORE(c)));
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

fmi2Status fmi2SetTime(fmi2Component c, fmi2Real time) { fbg_fmu_set_time(CORE(c), time); return fmi2OK; }
fmi2Status fmi2SetContinuousStates(fmi2Component c, const fmi2Real x[], size_t nx)
{ return STATUS(fbg_fmu_set_states(CORE(c), x, nx)); }
fmi2Status fmi2GetDerivatives(fmi2Component c, fmi2Real derivatives[], size_t nx)
{ return STATUS(fbg_fmu_get_derivatives(CORE(c), derivatives, nx)); }
fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real eventIndicators[], size_t ni)
{ return STATUS(fbg_fmu_get_event_indicators(CORE(c), eventIndicators, ni)); }
fmi2Status fmi2GetContinuousStates(fmi2Component c, fmi2Real x[], size_t nx)
{ return STATUS(fbg_fmu_get_states(CORE(c), x, nx)); }
fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component c, fmi2Real x_nominal[], size_t nx)
{ return STATUS(fbg_fmu_get_nominals(CORE(c), x_nominal, nx)); }

/* ---- Co-Simulation ------------------------------------------------------------------------- */

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[])
{ (void)vr; (void)order; (void)value; return STATUS(fbg_fmu_no_variables(CORE(c), nvr, "input")); }
fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[])
{ (void)vr; (void)order; (void)value; return nvr == 0 ? fmi2OK : UNSUPPORTED(c, "fmi2GetRealOutputDerivatives"); }

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint, fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint)
{
    double reached;
    (void)noSetFMUStatePriorToCurrentPoint;
    return STATUS(fbg_fmu_do_step(CORE(c), currentCommunicationPoint, communicationStepSize, &reached));
}

fmi2Status fmi2CancelStep(fmi2Component c) { return UNSUPPORTED(c, "fmi2CancelStep"); }

#define NO_STATUS(name, type) \
    fmi2Status name(fmi2Component c, const fmi2StatusKind s, type *value) \
    { (void)s; (void)value; return UNSUPPORTED(c, "asynchronous stepping (" #name ")"); }
NO_STATUS(fmi2GetStatus, fmi2Status)
NO_STATUS(fmi2GetIntegerStatus, fmi2Integer)
NO_STATUS(fmi2GetBooleanStatus, fmi2Boolean)
NO_STATUS(fmi2GetStringStatus, fmi2String)

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value)
{
    if (s != fmi2LastSuccessfulTime)
        return UNSUPPORTED(c, "asynchronous stepping (fmi2GetRealStatus)");
    *value = fbg_fmu_time(CORE(c));
    return fmi2OK;
}
