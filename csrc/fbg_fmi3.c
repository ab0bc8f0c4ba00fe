/* fbg_fmi3.c -- the FMI 3.0 interface of a model exported by fingerbg_compiler/fmu.py.
 *
 * A thin layer over the model glue of fbg_fmu.c (fbg_fmu.h: value references, modes and events,
 * Co-Simulation steps, directional derivatives), which it shares with the FMI 2.0 layer
 * (fbg_fmi2.c): the fmi3 calls become fbg_fmu calls, their results fmi3Status.  The FMI 3 headers
 * come from FMPy.  Model Exchange and Co-Simulation (without event mode); Scheduled Execution,
 * clocks and the FMU state are not provided (modelDescription.xml says so).  Every function of
 * fmi3Functions.h is defined: what the model has no use for is an error unless it concerns no
 * variable.  Nothing is global: every fmi3Instance owns its glue and callbacks.
 */
#include <stdlib.h>

#include "fmi3Functions.h"
#include "fbg_fmu.h"

typedef struct fmi3_instance {
    fbg_fmu *core;
    fmi3InstanceEnvironment env;
    fmi3LogMessageCallback log;
} fmi3_instance;

#define CORE(c) (((fmi3_instance *)(c))->core)
#define STATUS(rc) ((rc) == 0 ? fmi3OK : fmi3Error)
#define UNSUPPORTED(c, what) STATUS(fbg_fmu_unsupported(CORE(c), what))

/* fbg_fmu.h's value references are unsigned int: fmi3ValueReference is the same type here. */
typedef char fbg_vr_is_unsigned_int[sizeof(fmi3ValueReference) == sizeof(unsigned int) ? 1 : -1];

static void log_message(void *env, int error, const char *category, const char *message)
{
    fmi3_instance *c = (fmi3_instance *)env;
    if (c->log != NULL)
        c->log(c->env, error ? fmi3Error : fmi3OK, category, message);
}

static fmi3Instance instantiate(fmi3String token, int co_simulation, fmi3Boolean loggingOn,
                                fmi3InstanceEnvironment env, fmi3LogMessageCallback log)
{
    fmi3_instance *c = (fmi3_instance *)calloc(1, sizeof(fmi3_instance));
    if (c == NULL)
        return NULL;
    c->env = env;
    c->log = log;
    c->core = fbg_fmu_new(token, co_simulation, log_message, c, loggingOn);
    if (c->core == NULL) {
        free(c);
        return NULL;
    }
    return c;
}

/* ---- common functions --------------------------------------------------------------------- */

const char *fmi3GetVersion(void) { return fmi3Version; }

fmi3Status fmi3SetDebugLogging(fmi3Instance c, fmi3Boolean loggingOn, size_t n, const fmi3String categories[])
{
    (void)n;
    (void)categories;
    fbg_fmu_set_logging(CORE(c), loggingOn);
    return fmi3OK;
}

fmi3Instance fmi3InstantiateModelExchange(fmi3String instanceName, fmi3String instantiationToken,
                                          fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                          fmi3InstanceEnvironment instanceEnvironment, fmi3LogMessageCallback logMessage)
{
    (void)instanceName;
    (void)resourcePath;
    (void)visible;
    return instantiate(instantiationToken, 0, loggingOn, instanceEnvironment, logMessage);
}

fmi3Instance fmi3InstantiateCoSimulation(fmi3String instanceName, fmi3String instantiationToken,
                                         fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                         fmi3Boolean eventModeUsed, fmi3Boolean earlyReturnAllowed,
                                         const fmi3ValueReference requiredIntermediateVariables[],
                                         size_t nRequiredIntermediateVariables,
                                         fmi3InstanceEnvironment instanceEnvironment, fmi3LogMessageCallback logMessage,
                                         fmi3IntermediateUpdateCallback intermediateUpdate)
{
    (void)instanceName;
    (void)resourcePath;
    (void)visible;
    (void)earlyReturnAllowed;
    (void)requiredIntermediateVariables;
    (void)nRequiredIntermediateVariables;
    (void)intermediateUpdate;
    if (eventModeUsed) {  /* hasEventMode is false */
        if (logMessage != NULL)
            logMessage(instanceEnvironment, fmi3Error, "logStatusError", "this FMU has no event mode in Co-Simulation");
        return NULL;
    }
    return instantiate(instantiationToken, 1, loggingOn, instanceEnvironment, logMessage);
}

fmi3Instance fmi3InstantiateScheduledExecution(fmi3String instanceName, fmi3String instantiationToken,
                                               fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                               fmi3InstanceEnvironment instanceEnvironment,
                                               fmi3LogMessageCallback logMessage, fmi3ClockUpdateCallback clockUpdate,
                                               fmi3LockPreemptionCallback lockPreemption,
                                               fmi3UnlockPreemptionCallback unlockPreemption)
{
    (void)instanceName;
    (void)instantiationToken;
    (void)resourcePath;
    (void)visible;
    (void)loggingOn;
    (void)clockUpdate;
    (void)lockPreemption;
    (void)unlockPreemption;
    if (logMessage != NULL)
        logMessage(instanceEnvironment, fmi3Error, "logStatusError", "this FMU has no Scheduled Execution interface");
    return NULL;
}

void fmi3FreeInstance(fmi3Instance c)
{
    if (c == NULL)
        return;
    fbg_fmu_free(CORE(c));
    free(c);
}

fmi3Status fmi3EnterInitializationMode(fmi3Instance c, fmi3Boolean toleranceDefined, fmi3Float64 tolerance,
                                       fmi3Float64 startTime, fmi3Boolean stopTimeDefined, fmi3Float64 stopTime)
{
    (void)stopTimeDefined;
    (void)stopTime;
    fbg_fmu_setup(CORE(c), startTime, toleranceDefined, tolerance);
    return fmi3OK;
}

fmi3Status fmi3ExitInitializationMode(fmi3Instance c) { return STATUS(fbg_fmu_exit_initialization(CORE(c))); }
fmi3Status fmi3EnterEventMode(fmi3Instance c) { (void)c; return fmi3OK; }
fmi3Status fmi3Terminate(fmi3Instance c) { (void)c; return fmi3OK; }
fmi3Status fmi3Reset(fmi3Instance c) { return STATUS(fbg_fmu_reset(CORE(c))); }

/* ---- values -------------------------------------------------------------------------------- */

/* Every variable is a scalar: as many values as value references. */
static int wrong_count(fmi3Instance c, size_t nvr, size_t n_values)
{
    return nvr == n_values ? 0 : fbg_fmu_log_error(CORE(c), "%zu values for %zu scalar variables", n_values, nvr);
}

fmi3Status fmi3GetFloat64(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, fmi3Float64 values[],
                          size_t nValues)
{
    return STATUS(wrong_count(c, nvr, nValues) || fbg_fmu_get_reals(CORE(c), vr, nvr, values));
}

fmi3Status fmi3SetFloat64(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, const fmi3Float64 values[],
                          size_t nValues)
{
    return STATUS(wrong_count(c, nvr, nValues) || fbg_fmu_set_reals(CORE(c), vr, nvr, values));
}

#define NO_VARIABLES(name, type, const_) \
    fmi3Status name(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, const_ type values[], size_t n) \
    { (void)vr; (void)values; (void)n; return STATUS(fbg_fmu_no_variables(CORE(c), nvr, #type)); }
NO_VARIABLES(fmi3GetFloat32, fmi3Float32, )
NO_VARIABLES(fmi3GetInt8, fmi3Int8, )
NO_VARIABLES(fmi3GetUInt8, fmi3UInt8, )
NO_VARIABLES(fmi3GetInt16, fmi3Int16, )
NO_VARIABLES(fmi3GetUInt16, fmi3UInt16, )
NO_VARIABLES(fmi3GetInt32, fmi3Int32, )
NO_VARIABLES(fmi3GetUInt32, fmi3UInt32, )
NO_VARIABLES(fmi3GetInt64, fmi3Int64, )
NO_VARIABLES(fmi3GetUInt64, fmi3UInt64, )
NO_VARIABLES(fmi3GetBoolean, fmi3Boolean, )
NO_VARIABLES(fmi3GetString, fmi3String, )
NO_VARIABLES(fmi3SetFloat32, fmi3Float32, const)
NO_VARIABLES(fmi3SetInt8, fmi3Int8, const)
NO_VARIABLES(fmi3SetUInt8, fmi3UInt8, const)
NO_VARIABLES(fmi3SetInt16, fmi3Int16, const)
NO_VARIABLES(fmi3SetUInt16, fmi3UInt16, const)
NO_VARIABLES(fmi3SetInt32, fmi3Int32, const)
NO_VARIABLES(fmi3SetUInt32, fmi3UInt32, const)
NO_VARIABLES(fmi3SetInt64, fmi3Int64, const)
NO_VARIABLES(fmi3SetUInt64, fmi3UInt64, const)
NO_VARIABLES(fmi3SetBoolean, fmi3Boolean, const)
NO_VARIABLES(fmi3SetString, fmi3String, const)

fmi3Status fmi3GetBinary(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, size_t valueSizes[],
                         fmi3Binary values[], size_t n)
{ (void)vr; (void)valueSizes; (void)values; (void)n; return STATUS(fbg_fmu_no_variables(CORE(c), nvr, "Binary")); }
fmi3Status fmi3SetBinary(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, const size_t valueSizes[],
                         const fmi3Binary values[], size_t n)
{ (void)vr; (void)valueSizes; (void)values; (void)n; return STATUS(fbg_fmu_no_variables(CORE(c), nvr, "Binary")); }
fmi3Status fmi3GetClock(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, fmi3Clock values[])
{ (void)vr; (void)values; return STATUS(fbg_fmu_no_variables(CORE(c), nvr, "Clock")); }
fmi3Status fmi3SetClock(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, const fmi3Clock values[])
{ (void)vr; (void)values; return STATUS(fbg_fmu_no_variables(CORE(c), nvr, "Clock")); }

/* (providesPerElementDependencies is false: the dependencies are in modelDescription.xml) */
fmi3Status fmi3GetNumberOfVariableDependencies(fmi3Instance c, fmi3ValueReference vr, size_t *n)
{ (void)vr; (void)n; return UNSUPPORTED(c, "fmi3GetNumberOfVariableDependencies"); }
fmi3Status fmi3GetVariableDependencies(fmi3Instance c, fmi3ValueReference dependent, size_t elementIndicesOfDependent[],
                                       fmi3ValueReference independents[], size_t elementIndicesOfIndependents[],
                                       fmi3DependencyKind dependencyKinds[], size_t n)
{
    (void)dependent; (void)elementIndicesOfDependent; (void)independents; (void)elementIndicesOfIndependents;
    (void)dependencyKinds; (void)n;
    return UNSUPPORTED(c, "fmi3GetVariableDependencies");
}

fmi3Status fmi3GetDirectionalDerivative(fmi3Instance c, const fmi3ValueReference unknowns[], size_t nUnknowns,
                                        const fmi3ValueReference knowns[], size_t nKnowns, const fmi3Float64 seed[],
                                        size_t nSeed, fmi3Float64 sensitivity[], size_t nSensitivity)
{
    return STATUS(wrong_count(c, nKnowns, nSeed) || wrong_count(c, nUnknowns, nSensitivity)
                  || fbg_fmu_directional_derivative(CORE(c), unknowns, nUnknowns, knowns, nKnowns, seed, sensitivity));
}

/* ---- not supported (canGetAndSetFMUState, canSerializeFMUState, providesAdjointDerivatives are
 * false; no clocks, no configuration mode) ----------------------------------------------------- */

fmi3Status fmi3GetFMUState(fmi3Instance c, fmi3FMUState *s) { (void)s; return UNSUPPORTED(c, "fmi3GetFMUState"); }
fmi3Status fmi3SetFMUState(fmi3Instance c, fmi3FMUState s) { (void)s; return UNSUPPORTED(c, "fmi3SetFMUState"); }
fmi3Status fmi3FreeFMUState(fmi3Instance c, fmi3FMUState *s) { (void)s; return UNSUPPORTED(c, "fmi3FreeFMUState"); }
fmi3Status fmi3SerializedFMUStateSize(fmi3Instance c, fmi3FMUState s, size_t *n)
{ (void)s; (void)n; return UNSUPPORTED(c, "fmi3SerializedFMUStateSize"); }
fmi3Status fmi3SerializeFMUState(fmi3Instance c, fmi3FMUState s, fmi3Byte b[], size_t n)
{ (void)s; (void)b; (void)n; return UNSUPPORTED(c, "fmi3SerializeFMUState"); }
fmi3Status fmi3DeserializeFMUState(fmi3Instance c, const fmi3Byte b[], size_t n, fmi3FMUState *s)
{ (void)s; (void)b; (void)n; return UNSUPPORTED(c, "fmi3DeserializeFMUState"); }
fmi3Status fmi3GetAdjointDerivative(fmi3Instance c, const fmi3ValueReference unknowns[], size_t nUnknowns,
                                    const fmi3ValueReference knowns[], size_t nKnowns, const fmi3Float64 seed[],
                                    size_t nSeed, fmi3Float64 sensitivity[], size_t nSensitivity)
{
    (void)unknowns; (void)nUnknowns; (void)knowns; (void)nKnowns; (void)seed; (void)nSeed; (void)sensitivity;
    (void)nSensitivity;
    return UNSUPPORTED(c, "fmi3GetAdjointDerivative");
}
fmi3Status fmi3EnterConfigurationMode(fmi3Instance c) { return UNSUPPORTED(c, "the configuration mode"); }
fmi3Status fmi3ExitConfigurationMode(fmi3Instance c) { return UNSUPPORTED(c, "the configuration mode"); }

/* (no clocks: an error unless no variable is named) */
fmi3Status fmi3GetIntervalDecimal(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, fmi3Float64 intervals[],
                                  fmi3IntervalQualifier qualifiers[])
{ (void)vr; (void)intervals; (void)qualifiers; return STATUS(fbg_fmu_no_variables(CORE(c), nvr, "Clock")); }
fmi3Status fmi3GetIntervalFraction(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, fmi3UInt64 counters[],
                                   fmi3UInt64 resolutions[], fmi3IntervalQualifier qualifiers[])
{ (void)vr; (void)counters; (void)resolutions; (void)qualifiers; return STATUS(fbg_fmu_no_variables(CORE(c), nvr, "Clock")); }
fmi3Status fmi3GetShiftDecimal(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, fmi3Float64 shifts[])
{ (void)vr; (void)shifts; return STATUS(fbg_fmu_no_variables(CORE(c), nvr, "Clock")); }
fmi3Status fmi3GetShiftFraction(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, fmi3UInt64 counters[],
                                fmi3UInt64 resolutions[])
{ (void)vr; (void)counters; (void)resolutions; return STATUS(fbg_fmu_no_variables(CORE(c), nvr, "Clock")); }
fmi3Status fmi3SetIntervalDecimal(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, const fmi3Float64 intervals[])
{ (void)vr; (void)intervals; return STATUS(fbg_fmu_no_variables(CORE(c), nvr, "Clock")); }
fmi3Status fmi3SetIntervalFraction(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr,
                                   const fmi3UInt64 counters[], const fmi3UInt64 resolutions[])
{ (void)vr; (void)counters; (void)resolutions; return STATUS(fbg_fmu_no_variables(CORE(c), nvr, "Clock")); }
fmi3Status fmi3SetShiftDecimal(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, const fmi3Float64 shifts[])
{ (void)vr; (void)shifts; return STATUS(fbg_fmu_no_variables(CORE(c), nvr, "Clock")); }
fmi3Status fmi3SetShiftFraction(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, const fmi3UInt64 counters[],
                                const fmi3UInt64 resolutions[])
{ (void)vr; (void)counters; (void)resolutions; return STATUS(fbg_fmu_no_variables(CORE(c), nvr, "Clock")); }

/* ---- events (Model Exchange) ---------------------------------------------------------------- */

fmi3Status fmi3EvaluateDiscreteStates(fmi3Instance c) { (void)c; return fmi3OK; }  /* (none) */

fmi3Status fmi3UpdateDiscreteStates(fmi3Instance c, fmi3Boolean *discreteStatesNeedUpdate,
                                    fmi3Boolean *terminateSimulation, fmi3Boolean *nominalsOfContinuousStatesChanged,
                                    fmi3Boolean *valuesOfContinuousStatesChanged, fmi3Boolean *nextEventTimeDefined,
                                    fmi3Float64 *nextEventTime)
{
    *discreteStatesNeedUpdate = fmi3False;
    *terminateSimulation = fmi3False;
    *nominalsOfContinuousStatesChanged = fmi3False;
    *valuesOfContinuousStatesChanged = fmi3False;
    *nextEventTimeDefined = fmi3False;
    *nextEventTime = 0.0;
    return STATUS(fbg_fmu_event_update(CORE(c)));
}

/* ---- Model Exchange ------------------------------------------------------------------------ */

fmi3Status fmi3EnterContinuousTimeMode(fmi3Instance c) { (void)c; return fmi3OK; }

fmi3Status fmi3CompletedIntegratorStep(fmi3Instance c, fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi3Boolean *enterEventMode, fmi3Boolean *terminateSimulation)
{
    (void)c;
    (void)noSetFMUStatePriorToCurrentPoint;
    *enterEventMode = fmi3False;
    *terminateSimulation = fmi3False;
    return fmi3OK;
}

fmi3Status fmi3SetTime(fmi3Instance c, fmi3Float64 time) { fbg_fmu_set_time(CORE(c), time); return fmi3OK; }
fmi3Status fmi3SetContinuousStates(fmi3Instance c, const fmi3Float64 x[], size_t nx)
{ return STATUS(fbg_fmu_set_states(CORE(c), x, nx)); }
fmi3Status fmi3GetContinuousStateDerivatives(fmi3Instance c, fmi3Float64 derivatives[], size_t nx)
{ return STATUS(fbg_fmu_get_derivatives(CORE(c), derivatives, nx)); }
fmi3Status fmi3GetEventIndicators(fmi3Instance c, fmi3Float64 eventIndicators[], size_t ni)
{ return STATUS(fbg_fmu_get_event_indicators(CORE(c), eventIndicators, ni)); }
fmi3Status fmi3GetContinuousStates(fmi3Instance c, fmi3Float64 x[], size_t nx)
{ return STATUS(fbg_fmu_get_states(CORE(c), x, nx)); }
fmi3Status fmi3GetNominalsOfContinuousStates(fmi3Instance c, fmi3Float64 nominals[], size_t nx)
{ return STATUS(fbg_fmu_get_nominals(CORE(c), nominals, nx)); }
fmi3Status fmi3GetNumberOfEventIndicators(fmi3Instance c, size_t *n)
{ *n = fbg_fmu_n_event_indicators(CORE(c)); return fmi3OK; }
fmi3Status fmi3GetNumberOfContinuousStates(fmi3Instance c, size_t *n)
{ *n = fbg_fmu_n_states(CORE(c)); return fmi3OK; }

/* ---- Co-Simulation ------------------------------------------------------------------------- */

fmi3Status fmi3EnterStepMode(fmi3Instance c) { (void)c; return fmi3OK; }

fmi3Status fmi3GetOutputDerivatives(fmi3Instance c, const fmi3ValueReference vr[], size_t nvr, const fmi3Int32 orders[],
                                    fmi3Float64 values[], size_t n)
{
    (void)vr; (void)orders; (void)values; (void)n;
    return nvr == 0 ? fmi3OK : UNSUPPORTED(c, "fmi3GetOutputDerivatives");
}

fmi3Status fmi3DoStep(fmi3Instance c, fmi3Float64 currentCommunicationPoint, fmi3Float64 communicationStepSize,
                      fmi3Boolean noSetFMUStatePriorToCurrentPoint, fmi3Boolean *eventHandlingNeeded,
                      fmi3Boolean *terminateSimulation, fmi3Boolean *earlyReturn, fmi3Float64 *lastSuccessfulTime)
{
    double reached;
    int rc;
    (void)noSetFMUStatePriorToCurrentPoint;
    rc = fbg_fmu_do_step(CORE(c), currentCommunicationPoint, communicationStepSize, &reached);
    *eventHandlingNeeded = fmi3False;
    *terminateSimulation = fmi3False;
    *earlyReturn = fmi3False;
    *lastSuccessfulTime = reached;
    return STATUS(rc);
}

/* ---- Scheduled Execution ------------------------------------------------------------------- */

fmi3Status fmi3ActivateModelPartition(fmi3Instance c, fmi3ValueReference clockReference, fmi3Float64 activationTime)
{ (void)clockReference; (void)activationTime; return UNSUPPORTED(c, "Scheduled Execution"); }
