/*
 * Explicit Runge-Kutta integrators for the plant: fixed-step classic RK4 and Dormand-Prince 5(4)
 * with error control. Both integrate x' = f(x) (autonomous: inputs are frozen over the interval).
 */
#ifndef FJR_SOLVER_H
#define FJR_SOLVER_H

/* returns 0 on success, -1 if f failed */
typedef int (*RhsFunction)(void *context, const double *x, double *dx);

#define SOLVER_MAX_STATES 8

typedef enum { SolverOk = 0, SolverRhsFailed = 1, SolverStepUnderflow = 2, SolverTooManySteps = 3 } SolverResult;

/* n equal steps, each no larger than hMax, covering duration */
SolverResult rk4Integrate(RhsFunction f, void *context, double *x, int n, double duration, double hMax);

/* adaptive steps no larger than hMax covering duration; *hNext carries the step proposal
 * between calls (0 means "start at hMax"); error norm: RMS of e_i / (atol + rtol * |x_i|) */
SolverResult dopri45Integrate(RhsFunction f, void *context, double *x, int n, double duration, double hMax,
                              double rtol, double atol, double *hNext);

#endif /* FJR_SOLVER_H */
