/* run_model.c -- a program that uses a compiled model through its C API only (fbg_model_api.h),
 * for tests/test_c_api.py: no Python, no fingerbg_compiler.
 *
 *   run_model T_END N_OUT RTOL ATOL [name=value ...] [x:state=value ...] [s:parameter ...]
 *
 * sets the parameters and initial values named, simulates from 0 to T_END at N_OUT + 1 evenly
 * spaced output times and prints the state names, the output names and one line per output time
 * (t, states, outputs; %.17g); with s:parameter (a library compiled with --sensitivities) also a
 * line "d/d parameter,t,states...,outputs..." of the sensitivities per output time and parameter.  A
 * failure prints "error <code>: <text>" and exits with 1.  It first checks what the API promises for
 * bad input, for a progress callback that asks to stop and for a run repeated after one with other
 * settings,
 * and exits with 2 if that is not so.
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include MODEL_HEADER /* e.g. -DMODEL_HEADER='"msd.h"': the header fingerbg compile writes */

static int api_refuses_bad_input(void)
{
    fbgm_instance *m = fbgm_new(fbgm_model_defaults);
    fbg_settings s;
    int ok = m != NULL;
    ok = ok && fbgm_find_param("no such parameter") == -1 && fbgm_state_name(FBGM_N_STATES) == NULL;
    ok = ok && fbgm_n_states() == FBGM_N_STATES && fbgm_n_outputs() == FBGM_N_OUTPUTS;
    ok = ok && fbgm_set_param(m, FBGM_N_PARAMS, 1.0) == FBG_ERR_BAD_INPUT && strstr(fbgm_error(m), "no parameter");
    fbgm_default_settings(&s);
    s.version = FBGM_API_VERSION + 1;
    ok = ok && fbgm_set_settings(m, &s) == FBG_ERR_BAD_INPUT && strstr(fbgm_error(m), "version");
    fbgm_default_settings(&s);
    s.reserved_pointers[0] = &s;
    ok = ok && fbgm_set_settings(m, &s) == FBG_ERR_BAD_INPUT && strstr(fbgm_error(m), "reserved");
    fbgm_default_settings(&s);
    s.reserved_reals[1] = 1.0;
    ok = ok && fbgm_set_settings(m, &s) == FBG_ERR_BAD_INPUT && strstr(fbgm_error(m), "reserved");
    fbgm_default_settings(&s);
    s.stability_limit_detection = 7; /* (the run refuses it) */
    {
        double t[2] = {0.0, 0.1}, x[2 * (FBGM_N_STATES + 1)], y[2 * (FBGM_N_OUTPUTS + 1)];
        ok = ok && fbgm_set_settings(m, &s) == 0 && fbgm_run(m, 0.0, t, 2, x, y) == FBG_ERR_BAD_INPUT &&
             strstr(fbgm_error(m), "stability_limit_detection");
    }
    fbgm_free(m);
    return ok;
}

/* An instance keeps its solver's objects between runs: a second run, after one with other solver
 * settings, gives the first run's numbers bit for bit. */
static int runs_repeat_bit_for_bit(void)
{
    fbgm_instance *m = fbgm_new(fbgm_model_defaults);
    fbg_settings s;
    double t[3] = {0.0, 0.5, 1.0}, x[3][3 * (FBGM_N_STATES + 1)], y[3][3 * (FBGM_N_OUTPUTS + 1)];
    int ok = m != NULL;
    memset(x, 0, sizeof x);
    memset(y, 0, sizeof y);
    ok = ok && fbgm_run(m, 0.0, t, 3, x[0], y[0]) == 0;
    fbgm_default_settings(&s);
    s.max_order = 2;
    s.lsetup_frequency = 3;
    s.delta_gamma_max = 0.05;
    s.stability_limit_detection = 1;
    ok = ok && fbgm_set_settings(m, &s) == 0 && fbgm_run(m, 0.0, t, 3, x[1], y[1]) == 0;
    fbgm_default_settings(&s);
    ok = ok && fbgm_set_settings(m, &s) == 0 && fbgm_run(m, 0.0, t, 3, x[2], y[2]) == 0;
    ok = ok && memcmp(x[0], x[2], sizeof x[0]) == 0 && memcmp(y[0], y[2], sizeof y[0]) == 0 &&
         memcmp(x[0], x[1], sizeof x[0]) != 0; /* (the other settings were taken) */
    fbgm_free(m);
    return ok;
}

/* A progress callback that counts its calls in *user and asks to stop at the third. */
static int stop_at_third_call(void *user, double t, double t_end, long steps)
{
    int *calls = user;
    (void)t;
    (void)t_end;
    (void)steps;
    return ++*calls == 3;
}

/* The progress callback of the settings: called at every output time with interval 0, and a
 * nonzero return stops the run with FBG_ERR_INTERRUPTED, the rows before kept. */
static int progress_stops_the_run(void)
{
    fbgm_instance *m = fbgm_new(fbgm_model_defaults);
    fbg_settings s;
    double t[5] = {0.0, 0.25, 0.5, 0.75, 1.0}, x[5 * (FBGM_N_STATES + 1)], y[5 * (FBGM_N_OUTPUTS + 1)];
    int calls = 0, ok = m != NULL;
    fbgm_default_settings(&s);
    s.progress = stop_at_third_call;
    s.progress_user = &calls;
    s.progress_interval = 0.0;
    ok = ok && fbgm_set_settings(m, &s) == 0 && fbgm_run(m, 0.0, t, 5, x, y) == FBG_ERR_INTERRUPTED;
    ok = ok && calls == 3 && fbgm_last_stats(m)->n_written == 3 && fbgm_last_stats(m)->t_reached == 0.5;
    fbgm_free(m);
    return ok;
}

static int set_named(fbgm_instance *m, const char *arg)
{
    const char *eq = strchr(arg, '=');
    char name[256];
    int is_state = strncmp(arg, "x:", 2) == 0;
    const char *start = is_state ? arg + 2 : arg;
    if (eq == NULL || (size_t)(eq - start) >= sizeof name)
        return -1;
    memcpy(name, start, (size_t)(eq - start));
    name[eq - start] = '\0';
    if (is_state)
        return fbgm_set_initial(m, fbgm_find_state(name), atof(eq + 1));
    return fbgm_set_param(m, fbgm_find_param(name), atof(eq + 1));
}

int main(int argc, char **argv)
{
    if (argc < 5 || !api_refuses_bad_input() || !progress_stops_the_run() || !runs_repeat_bit_for_bit())
        return 2;
    double t_end = atof(argv[1]);
    int n = atoi(argv[2]) + 1;
    fbgm_instance *m = fbgm_new(fbgm_model_defaults);
    fbg_settings s;
    fbgm_default_settings(&s);
    s.rtol = atof(argv[3]);
    s.atol = atof(argv[4]);
    if (fbgm_set_settings(m, &s) != 0)
        return 2;
    int sens_params[16], n_sens = 0;
    for (int a = 5; a < argc; a++)
        if (strncmp(argv[a], "s:", 2) == 0 && n_sens < 16)
            sens_params[n_sens++] = fbgm_find_param(argv[a] + 2);
    for (int a = 5; a < argc; a++)
        if (strncmp(argv[a], "s:", 2) != 0 && set_named(m, argv[a]) != 0) {
            printf("error: %s: %s\n", argv[a], fbgm_error(m));
            return 1;
        }
    double *t = malloc(sizeof(double) * (size_t)n);
    double *x = malloc(sizeof(double) * (size_t)n * (FBGM_N_STATES + 1));
    double *y = malloc(sizeof(double) * (size_t)n * (FBGM_N_OUTPUTS + 1));
    double *xs = malloc(sizeof(double) * (size_t)n * (size_t)(n_sens + 1) * (FBGM_N_STATES + 1));
    double *ys = malloc(sizeof(double) * (size_t)n * (size_t)(n_sens + 1) * (FBGM_N_OUTPUTS + 1));
    for (int i = 0; i < n; i++)
        t[i] = t_end * i / (n - 1);
    s.n_sens = n_sens;
    s.sens_params = sens_params;
    s.sens_x_out = xs;
    s.sens_y_out = ys;
    if (n_sens > 0 && fbgm_set_settings(m, &s) != 0) {
        printf("error: %s\n", fbgm_error(m));
        return 1;
    }
    int rc = fbgm_run(m, 0.0, t, n, x, y);
    if (rc != 0) {
        printf("error %d: %s\n", rc, fbgm_error(m));
        return 1;
    }
    for (int j = 0; j < fbgm_n_states(); j++)
        printf("%s%s", j ? "," : "", fbgm_state_name(j));
    printf("\n");
    for (int j = 0; j < fbgm_n_outputs(); j++)
        printf("%s%s", j ? "," : "", fbgm_output_name(j));
    printf("\n");
    for (int i = 0; i < n; i++) {
        printf("%.17g", t[i]);
        for (int j = 0; j < FBGM_N_STATES; j++)
            printf(",%.17g", x[i * FBGM_N_STATES + j]);
        for (int j = 0; j < FBGM_N_OUTPUTS; j++)
            printf(",%.17g", y[i * FBGM_N_OUTPUTS + j]);
        printf("\n");
    }
    for (int i = 0; i < n; i++)
        for (int k = 0; k < n_sens; k++) {
            printf("d/d %s,%.17g", fbgm_param_name(sens_params[k]), t[i]);
            for (int j = 0; j < FBGM_N_STATES; j++)
                printf(",%.17g", xs[(i * n_sens + k) * FBGM_N_STATES + j]);
            for (int j = 0; j < FBGM_N_OUTPUTS; j++)
                printf(",%.17g", ys[(i * n_sens + k) * FBGM_N_OUTPUTS + j]);
            printf("\n");
        }
    printf("steps %ld events %ld\n", fbgm_last_stats(m)->steps, fbgm_last_stats(m)->n_events);
    free(t);
    free(x);
    free(y);
    free(xs);
    free(ys);
    fbgm_free(m);
    return 0;
}
