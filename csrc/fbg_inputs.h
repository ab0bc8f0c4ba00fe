/* fbg_inputs.h -- tabulated inputs inside the runtime (private to the runtime library).
 *
 * A run integrates piece by piece between the breakpoints of its input tables: within a piece each
 * input is one formula (a constant for a held value, a line for a linear segment), so that no step
 * of CVODE spans a jump or a kink, and the evaluations at the end of a piece see the piece's own
 * formula, not the value that starts the next one.
 */
#ifndef FBG_INPUTS_H
#define FBG_INPUTS_H

#include <stddef.h>

#include "fbg_runtime.h"

typedef struct fbg_input_run {
    const fbg_input_table *tables;  /* model->n_inputs tables */
    int n;                          /* model->n_inputs if some table is given, else 0: nothing to do */
    int first;                      /* the index in p of input 0 (n_params - n_inputs) */
    int *segment;                   /* per input, its piece: the last breakpoint <= the piece's start
                                     * (-1: before the first one) */
    double piece_end;               /* the first breakpoint after the piece's start (INFINITY: none) */
} fbg_input_run;

/* 0 if every table is well formed (fbg_input_table in fbg_runtime.h), else 1 with the cause in why. */
int fbg_inputs_check(const fbg_model *model, const fbg_input_table *tables, char *why, size_t size);
/* Prepare r for a run from t0 (tables may be NULL).  Returns 0, or 1 if out of memory. */
int fbg_inputs_begin(fbg_input_run *r, const fbg_model *model, const fbg_input_table *tables, double t0);
void fbg_inputs_free(fbg_input_run *r);
/* The piece that starts at t (right-continuous: a breakpoint at t starts it). */
void fbg_inputs_piece(fbg_input_run *r, double t);
/* Write each tabulated input's value at t, by its piece's formula, into p[first + j]. */
void fbg_inputs_write(const fbg_input_run *r, double t, double *p);

#endif
