/* run_inputs.c -- the input of models/examples/rc_driven.bg driven through the C API only, for
 * tests/test_c_api.py: a held table of input values (fbg_settings.inputs), then a constant input set
 * as the parameter it is (the last FBGM_N_INPUTS parameters are the inputs).  Prints one line per
 * output time: t, the capacitor voltage under the table, under the constant u = 3.  Exits with 2 if
 * the settings accept a wrong number of tables, with 1 on a failed run.
 */
#include <stdio.h>
#include <string.h>

#include MODEL_HEADER

#define N_OUT 7

int main(void)
{
    fbgm_instance *m = fbgm_new(fbgm_model_defaults);
    const double tk[4] = {0.0, 0.73, 1.31, 2.17}, vk[4] = {1.0, -2.0, 0.5, 3.0};
    fbg_input_table table = {4, FBG_INPUT_HOLD, tk, vk};
    double t[N_OUT] = {0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0};
    double x[N_OUT * FBGM_N_STATES], y_table[N_OUT * FBGM_N_OUTPUTS], y_const[N_OUT * FBGM_N_OUTPUTS];
    int v_c = fbgm_find_output("v_C"), u = fbgm_find_param("u");
    fbg_settings s;

    if (m == NULL || FBGM_N_INPUTS != 1 || fbgm_n_inputs() != 1 || u != FBGM_N_PARAMS - 1 || v_c < 0)
        return 2;
    fbgm_default_settings(&s);
    s.rtol = 1e-10;
    s.atol = 1e-12;
    s.inputs = &table;
    s.n_inputs = 2;
    if (fbgm_set_settings(m, &s) != FBG_ERR_BAD_INPUT || strstr(fbgm_error(m), "one table per input") == NULL)
        return 2;
    s.n_inputs = 1;
    if (fbgm_set_settings(m, &s) != 0 || fbgm_run(m, 0.0, t, N_OUT, x, y_table) != 0) {
        printf("error: %s\n", fbgm_error(m));
        return 1;
    }
    s.inputs = NULL;
    s.n_inputs = 0;
    if (fbgm_set_settings(m, &s) != 0 || fbgm_set_param(m, u, 3.0) != 0 || fbgm_run(m, 0.0, t, N_OUT, x, y_const) != 0) {
        printf("error: %s\n", fbgm_error(m));
        return 1;
    }
    for (int i = 0; i < N_OUT; i++)
        printf("%.17g,%.17g,%.17g\n", t[i], y_table[i * FBGM_N_OUTPUTS + v_c], y_const[i * FBGM_N_OUTPUTS + v_c]);
    fbgm_free(m);
    return 0;
}
