/* fbg_inputs.c -- tabulated inputs: checking the tables, the pieces between their breakpoints and
 * the inputs' values (see fbg_inputs.h; the run loop in fbg_runtime.c stops CVODE at each piece's
 * end and restarts it there). */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>

#include "fbg_inputs.h"

int fbg_inputs_check(const fbg_model *model, const fbg_input_table *tables, char *why, size_t size)
{
    if (tables == NULL)
        return 0;
    for (int j = 0; j < model->n_inputs; j++) {
        const fbg_input_table *tab = tables + j;
        if (tab->n < 0 || (tab->n > 0 && (tab->t == NULL || tab->v == NULL))) {
            snprintf(why, size, "input %d: a table of %d points without its arrays", j, tab->n);
            return 1;
        }
        if (tab->interpolation != FBG_INPUT_LINEAR && tab->interpolation != FBG_INPUT_HOLD) {
            snprintf(why, size, "input %d: unknown interpolation %d", j, tab->interpolation);
            return 1;
        }
        for (int k = 0; k < tab->n; k++) {
            if (!isfinite(tab->t[k]) || !isfinite(tab->v[k])) {
                snprintf(why, size, "input %d: point %d (t = %g, value %g) is not finite", j, k, tab->t[k], tab->v[k]);
                return 1;
            }
            if (k > 0 && !(tab->t[k] > tab->t[k - 1])) {
                snprintf(why, size, "input %d: the times are not increasing at point %d (t = %.17g after %.17g)", j,
                         k, tab->t[k], tab->t[k - 1]);
                return 1;
            }
        }
    }
    return 0;
}

int fbg_inputs_begin(fbg_input_run *r, const fbg_model *model, const fbg_input_table *tables, double t0)
{
    int given = 0;
    r->tables = tables;
    r->n = 0;
    r->first = model->n_params - model->n_inputs;
    r->segment = NULL;
    r->piece_end = INFINITY;
    for (int j = 0; tables != NULL && j < model->n_inputs; j++)
        given |= tables[j].n > 0;
    if (!given)
        return 0;
    r->segment = (int *)malloc((size_t)model->n_inputs * sizeof(int));
    if (r->segment == NULL)
        return 1;
    r->n = model->n_inputs;
    fbg_inputs_piece(r, t0);
    return 0;
}

void fbg_inputs_free(fbg_input_run *r)
{
    free(r->segment);
    r->segment = NULL;
    r->n = 0;
}

/* The last breakpoint of tab at or before t, -1 if t is before the first (bisection). */
static int last_breakpoint(const fbg_input_table *tab, double t)
{
    int lo = -1, hi = tab->n; /* tab->t[lo] <= t < tab->t[hi], with t[-1] = -inf and t[n] = +inf */
    while (hi - lo > 1) {
        int mid = lo + (hi - lo) / 2;
        if (tab->t[mid] <= t)
            lo = mid;
        else
            hi = mid;
    }
    return lo;
}

void fbg_inputs_piece(fbg_input_run *r, double t)
{
    r->piece_end = INFINITY;
    for (int j = 0; j < r->n; j++) {
        const fbg_input_table *tab = r->tables + j;
        if (tab->n == 0)
            continue;
        r->segment[j] = last_breakpoint(tab, t);
        if (r->segment[j] + 1 < tab->n)
            r->piece_end = fmin(r->piece_end, tab->t[r->segment[j] + 1]);
    }
}

void fbg_inputs_write(const fbg_input_run *r, double t, double *p)
{
    for (int j = 0; j < r->n; j++) {
        const fbg_input_table *tab = r->tables + j;
        int k = r->segment[j];
        double value;
        if (tab->n == 0)
            continue;
        if (k < 0)
            value = tab->v[0]; /* before the table: its first value */
        else if (k + 1 >= tab->n || tab->interpolation == FBG_INPUT_HOLD)
            value = tab->v[k]; /* after it: its last; or held */
        else
            value = tab->v[k] + (tab->v[k + 1] - tab->v[k]) * ((t - tab->t[k]) / (tab->t[k + 1] - tab->t[k]));
        p[r->first + j] = value;
    }
}
