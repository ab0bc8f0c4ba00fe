/* fbg_fmu.h -- the model glue of an FMU exported by fingerbg_compiler/fmu.py, shared by its FMI 2.0
 * and FMI 3.0 layers (fbg_fmi2.c, fbg_fmi3.c), which only translate the standard's calls into
 * these and the results into fmi2Status / fmi3Status.
 *
 * An fbg_fmu is one instance of the model: its parameters, time, state and switching modes, and
 * the buffers of its evaluations.  Functions returning int give 0 on success and 1 on an error,
 * which they have logged (through the layer's logger) before returning.
 *
 * Value references, the same in both versions (fmu.py writes the same numbering into
 * modelDescription.xml): the states 0 .. n-1, their derivatives n .. 2n-1, the parameters from 2n,
 * then the top-level inputs (the last parameter slots), the outputs, then the event indicators
 * (variables in FMI 3 only) and time (FMI 3's independent variable).
 */
#ifndef FBG_FMU_H
#define FBG_FMU_H

#include <stddef.h>

typedef struct fbg_fmu fbg_fmu;

/* The layer's logger: `error` 0 for an informational message, 1 for an error. */
typedef void (*fbg_fmu_logger)(void *env, int error, const char *category, const char *message);

/* A new instance (NULL on a wrong token, which is logged, or out of memory).  `token` is the GUID
 * (FMI 2) or instantiationToken (FMI 3) the importer read from modelDescription.xml; `env` is passed
 * to `log`; `co_simulation` makes the tolerance of fbg_fmu_setup the integrator's. */
fbg_fmu *fbg_fmu_new(const char *token, int co_simulation, fbg_fmu_logger log, void *env, int logging);
void fbg_fmu_free(fbg_fmu *c);
void fbg_fmu_set_logging(fbg_fmu *c, int logging);
int fbg_fmu_log_error(fbg_fmu *c, const char *fmt, ...);  /* returns 1 */

/* The experiment: start time and, if defined, the relative tolerance of Co-Simulation. */
void fbg_fmu_setup(fbg_fmu *c, double start_time, int tolerance_defined, double tolerance);
int fbg_fmu_exit_initialization(fbg_fmu *c);  /* states fixed, modes from the state */
int fbg_fmu_reset(fbg_fmu *c);

/* Float64 (Real) variables by value reference. */
int fbg_fmu_get_reals(fbg_fmu *c, const unsigned int vr[], size_t n, double values[]);
int fbg_fmu_set_reals(fbg_fmu *c, const unsigned int vr[], size_t n, const double values[]);
/* The partial derivatives of `unknowns` (derivatives, outputs or states) along `seed`, a direction
 * in the space of the `knowns` (states and inputs), analytically: df/dx, df/du, dy/dx and dy/du,
 * with the switching modes as they are. */
int fbg_fmu_directional_derivative(fbg_fmu *c, const unsigned int unknowns[], size_t n_unknowns,
                                   const unsigned int knowns[], size_t n_knowns, const double seed[],
                                   double sensitivity[]);

/* Model Exchange. */
size_t fbg_fmu_n_states(const fbg_fmu *c);
size_t fbg_fmu_n_event_indicators(const fbg_fmu *c);
void fbg_fmu_set_time(fbg_fmu *c, double t);
double fbg_fmu_time(const fbg_fmu *c);
int fbg_fmu_set_states(fbg_fmu *c, const double x[], size_t n);
int fbg_fmu_get_states(fbg_fmu *c, double x[], size_t n);
int fbg_fmu_get_derivatives(fbg_fmu *c, double xdot[], size_t n);
int fbg_fmu_get_event_indicators(fbg_fmu *c, double g[], size_t n);
int fbg_fmu_get_nominals(fbg_fmu *c, double nominals[], size_t n);
int fbg_fmu_event_update(fbg_fmu *c);  /* at an event: every surface takes the side the state moves to */

/* Co-Simulation: one communication step over [t, t + h]; *t_reached is where the state now is. */
int fbg_fmu_do_step(fbg_fmu *c, double t, double h, double *t_reached);

/* What the FMU does not have: an error unless the call concerns no variable (n == 0). */
int fbg_fmu_no_variables(fbg_fmu *c, size_t n, const char *type);
int fbg_fmu_unsupported(fbg_fmu *c, const char *what);  /* returns 1 */

#endif
