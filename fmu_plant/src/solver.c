/*
 * Explicit Runge-Kutta integrators (see solver.h). The Dormand-Prince 5(4) pair is the one
 * of Dormand & Prince (1980) with local extrapolation (the 5th-order solution is propagated)
 * and first-same-as-last reuse of the final stage.
 */
#include <math.h>
#include <string.h>

#include "solver.h"

SolverResult rk4Integrate(RhsFunction f, void *context, double *x, int n, double duration, double hMax) {
    double k1[SOLVER_MAX_STATES], k2[SOLVER_MAX_STATES], k3[SOLVER_MAX_STATES], k4[SOLVER_MAX_STATES];
    double y[SOLVER_MAX_STATES];
    /* the smallest number of equal steps not larger than hMax (a relative slack of 1e-12 keeps
     * duration == k * hMax from rounding up to k + 1 steps) */
    const int steps = (int)ceil(duration / hMax * (1.0 - 1e-12));
    const double h = duration / (steps > 0 ? steps : 1);
    int i;
    int s;

    for (s = 0; s < steps; s++) {
        if (f(context, x, k1)) return SolverRhsFailed;
        for (i = 0; i < n; i++) y[i] = x[i] + 0.5 * h * k1[i];
        if (f(context, y, k2)) return SolverRhsFailed;
        for (i = 0; i < n; i++) y[i] = x[i] + 0.5 * h * k2[i];
        if (f(context, y, k3)) return SolverRhsFailed;
        for (i = 0; i < n; i++) y[i] = x[i] + h * k3[i];
        if (f(context, y, k4)) return SolverRhsFailed;
        for (i = 0; i < n; i++) x[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
    }
    return SolverOk;
}

/* Dormand-Prince 5(4) tableau */
static const double A21 = 1.0 / 5.0;
static const double A31 = 3.0 / 40.0, A32 = 9.0 / 40.0;
static const double A41 = 44.0 / 45.0, A42 = -56.0 / 15.0, A43 = 32.0 / 9.0;
static const double A51 = 19372.0 / 6561.0, A52 = -25360.0 / 2187.0, A53 = 64448.0 / 6561.0,
                    A54 = -212.0 / 729.0;
static const double A61 = 9017.0 / 3168.0, A62 = -355.0 / 33.0, A63 = 46732.0 / 5247.0, A64 = 49.0 / 176.0,
                    A65 = -5103.0 / 18656.0;
static const double B1 = 35.0 / 384.0, B3 = 500.0 / 1113.0, B4 = 125.0 / 192.0, B5 = -2187.0 / 6784.0,
                    B6 = 11.0 / 84.0;
/* difference between the 5th- and the embedded 4th-order weights */
static const double E1 = 71.0 / 57600.0, E3 = -71.0 / 16695.0, E4 = 71.0 / 1920.0, E5 = -17253.0 / 339200.0,
                    E6 = 22.0 / 525.0, E7 = -1.0 / 40.0;

#define MAX_STEPS_PER_CALL 1000000

SolverResult dopri45Integrate(RhsFunction f, void *context, double *x, int n, double duration, double hMax,
                              double rtol, double atol, double *hNext) {
    double k1[SOLVER_MAX_STATES], k2[SOLVER_MAX_STATES], k3[SOLVER_MAX_STATES], k4[SOLVER_MAX_STATES];
    double k5[SOLVER_MAX_STATES], k6[SOLVER_MAX_STATES], k7[SOLVER_MAX_STATES];
    double y[SOLVER_MAX_STATES], xNew[SOLVER_MAX_STATES];
    double done = 0.0;
    double h = (*hNext > 0.0 && *hNext < hMax) ? *hNext : hMax;
    int steps = 0;
    int i;

    if (duration <= 0.0) return SolverOk;
    /* stages depend on the frozen inputs, so k1 is evaluated afresh on every call */
    if (f(context, x, k1)) return SolverRhsFailed;

    while (done < duration) {
        const double remaining = duration - done;
        int last = 0;
        double hStep = h;
        double errSum = 0.0;
        double err;
        double factor;

        if (++steps > MAX_STEPS_PER_CALL) return SolverTooManySteps;
        if (hStep >= remaining * (1.0 - 1e-12)) {
            hStep = remaining;
            last = 1;
        }
        if (hStep <= 1e-14 * duration) return SolverStepUnderflow;

        for (i = 0; i < n; i++) y[i] = x[i] + hStep * A21 * k1[i];
        if (f(context, y, k2)) return SolverRhsFailed;
        for (i = 0; i < n; i++) y[i] = x[i] + hStep * (A31 * k1[i] + A32 * k2[i]);
        if (f(context, y, k3)) return SolverRhsFailed;
        for (i = 0; i < n; i++) y[i] = x[i] + hStep * (A41 * k1[i] + A42 * k2[i] + A43 * k3[i]);
        if (f(context, y, k4)) return SolverRhsFailed;
        for (i = 0; i < n; i++) y[i] = x[i] + hStep * (A51 * k1[i] + A52 * k2[i] + A53 * k3[i] + A54 * k4[i]);
        if (f(context, y, k5)) return SolverRhsFailed;
        for (i = 0; i < n; i++)
            y[i] = x[i] + hStep * (A61 * k1[i] + A62 * k2[i] + A63 * k3[i] + A64 * k4[i] + A65 * k5[i]);
        if (f(context, y, k6)) return SolverRhsFailed;
        for (i = 0; i < n; i++)
            xNew[i] = x[i] + hStep * (B1 * k1[i] + B3 * k3[i] + B4 * k4[i] + B5 * k5[i] + B6 * k6[i]);
        if (f(context, xNew, k7)) return SolverRhsFailed;

        for (i = 0; i < n; i++) {
            const double e = hStep * (E1 * k1[i] + E3 * k3[i] + E4 * k4[i] + E5 * k5[i] + E6 * k6[i] + E7 * k7[i]);
            const double scale = atol + rtol * fmax(fabs(x[i]), fabs(xNew[i]));
            errSum += (e / scale) * (e / scale);
        }
        err = sqrt(errSum / n);
        if (!(err == err)) return SolverRhsFailed; /* NaN in the state */

        /* standard controller: 0.9 * err^(-1/5), growth limited to [0.2, 5] */
        factor = err > 0.0 ? 0.9 * pow(err, -0.2) : 5.0;
        if (factor > 5.0) factor = 5.0;
        if (factor < 0.2) factor = 0.2;

        if (err <= 1.0) {
            memcpy(x, xNew, (size_t)n * sizeof(double));
            memcpy(k1, k7, (size_t)n * sizeof(double));
            done = last ? duration : done + hStep;
            /* a step shortened to hit the end of the interval does not shrink the proposal */
            h = fmin(hMax, (last ? fmax(h, hStep * factor) : hStep * factor));
        } else {
            h = hStep * (factor < 1.0 ? factor : 1.0);
        }
    }
    *hNext = h;
    return SolverOk;
}
