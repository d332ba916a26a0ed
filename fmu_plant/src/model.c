/*
 * FJRPlant equations and per-variable access. No FMI API function lives here.
 *
 *   D(q) q'' + C(q, q') q' + G(q) + F(q') = K (r qm - q) + d_link
 *   J qm'' + B qm' + r K (r qm - q)       = clamp(tau, -tau_max, tau_max) + d_motor
 *
 * with per-joint diagonal K, J, B, r and F_i = fv_i q'_i + fc_i tanh(q'_i / fc_eps).
 */
#include <math.h>
#include <string.h>

#include "model.h"
#include "solver.h"

/* ---- start values and names, straight from the table in config.h ---- */

#define FJR_NAME_ENTRY(id, name, type, causality, variability, start, unit, description) name,
static const char *const variableNames[N_VARIABLES] = {FJR_VARIABLES(FJR_NAME_ENTRY)};

const char *variableName(ValueReference vr) {
    return (unsigned)vr < (unsigned)N_VARIABLES ? variableNames[vr] : "(unknown)";
}

/* ---- per-variable storage ---- */

static double *realAddress(ModelData *md, ValueReference vr) {
    switch (vr) {
        case vr_tau_1: return &md->tau[0];
        case vr_tau_2: return &md->tau[1];
        case vr_d_link_1: return &md->d_link[0];
        case vr_d_link_2: return &md->d_link[1];
        case vr_d_motor_1: return &md->d_motor[0];
        case vr_d_motor_2: return &md->d_motor[1];
        case vr_m_1: return &md->m[0];
        case vr_m_2: return &md->m[1];
        case vr_l_1: return &md->l[0];
        case vr_l_2: return &md->l[1];
        case vr_lc_1: return &md->lc[0];
        case vr_lc_2: return &md->lc[1];
        case vr_I_1: return &md->I[0];
        case vr_I_2: return &md->I[1];
        case vr_g: return &md->g;
        case vr_K_1: return &md->K[0];
        case vr_K_2: return &md->K[1];
        case vr_J_1: return &md->J[0];
        case vr_J_2: return &md->J[1];
        case vr_B_1: return &md->B[0];
        case vr_B_2: return &md->B[1];
        case vr_r_1: return &md->r[0];
        case vr_r_2: return &md->r[1];
        case vr_fv_1: return &md->fv[0];
        case vr_fv_2: return &md->fv[1];
        case vr_fc_1: return &md->fc[0];
        case vr_fc_2: return &md->fc[1];
        case vr_fc_eps: return &md->fc_eps;
        case vr_tau_max: return &md->tau_max;
        case vr_q0_1: return &md->q0[0];
        case vr_q0_2: return &md->q0[1];
        case vr_qd0_1: return &md->qd0[0];
        case vr_qd0_2: return &md->qd0[1];
        case vr_qm0_1: return &md->qm0[0];
        case vr_qm0_2: return &md->qm0[1];
        case vr_qmd0_1: return &md->qmd0[0];
        case vr_qmd0_2: return &md->qmd0[1];
        case vr_h_max: return &md->h_max;
        case vr_rtol: return &md->rtol;
        default: return NULL;
    }
}

static int *integerAddress(ModelData *md, ValueReference vr) {
    switch (vr) {
        case vr_coupling: return &md->coupling;
        case vr_solver: return &md->solver;
        default: return NULL;
    }
}

static double tauApplied(const ModelData *md, int j) {
    const double t = md->tau[j];
    return t > md->tau_max ? md->tau_max : (t < -md->tau_max ? -md->tau_max : t);
}

static int isSaturated(const ModelData *md, int j) { return fabs(md->tau[j]) > md->tau_max; }

static double springTorque(const ModelData *md, int j) {
    return md->K[j] * (md->r[j] * md->x[4 + j] - md->x[j]);
}

static void startValue_Real(ModelData *md, ValueReference vr, double start) {
    double *p = realAddress(md, vr);
    if (p) *p = start;
}
static void startValue_Integer(ModelData *md, ValueReference vr, double start) {
    int *p = integerAddress(md, vr);
    if (p) *p = (int)start;
}
static void startValue_Boolean(ModelData *md, ValueReference vr, double start) {
    if (vr == vr_start_at_equilibrium) md->start_at_equilibrium = start != 0.0;
}



void setStartValues(ModelData *md) {
    memset(md, 0, sizeof(*md));
    /* each row's start is stored through the same setter the environment uses; rows of other
     * types are skipped by the type test inside the macro */
#define FJR_START_ENTRY(id, name, type, causality, variability, start, unit, description) \
    startValue_##type(md, vr_##id, start);
    FJR_VARIABLES(FJR_START_ENTRY)
#undef FJR_START_ENTRY
}

fmi2Status getRealVariable(ModelInstance *comp, ValueReference vr, double *value) {
    ModelData *md = &comp->md;
    double *p;
    switch (vr) {
        case vr_q_1: *value = md->x[0]; return fmi2OK;
        case vr_q_2: *value = md->x[1]; return fmi2OK;
        case vr_qd_1: *value = md->x[2]; return fmi2OK;
        case vr_qd_2: *value = md->x[3]; return fmi2OK;
        case vr_qm_1: *value = md->x[4]; return fmi2OK;
        case vr_qm_2: *value = md->x[5]; return fmi2OK;
        case vr_qmd_1: *value = md->x[6]; return fmi2OK;
        case vr_qmd_2: *value = md->x[7]; return fmi2OK;
        case vr_tau_applied_1: *value = tauApplied(md, 0); return fmi2OK;
        case vr_tau_applied_2: *value = tauApplied(md, 1); return fmi2OK;
        case vr_tau_spring_1: *value = springTorque(md, 0); return fmi2OK;
        case vr_tau_spring_2: *value = springTorque(md, 1); return fmi2OK;
        default: break;
    }
    p = realAddress(md, vr);
    if (!p) {
        logError(comp, "fmi2GetReal: expected the value reference of a Real variable but was %u (%s).",
                 (unsigned)vr, variableName(vr));
        return fmi2Error;
    }
    *value = *p;
    return fmi2OK;
}

fmi2Status setRealVariable(ModelInstance *comp, ValueReference vr, double value) {
    double *p = realAddress(&comp->md, vr);
    if (!p) {
        logError(comp, "fmi2SetReal: expected the value reference of a Real input or parameter but was %u (%s).",
                 (unsigned)vr, variableName(vr));
        return fmi2Error;
    }
    if (!isfinite(value)) {
        logError(comp, "fmi2SetReal: expected a finite value for %s but was %g; the value was not stored.",
                 variableName(vr), value);
        return fmi2Error;
    }
    *p = value;
    return fmi2OK;
}

fmi2Status getIntegerVariable(ModelInstance *comp, ValueReference vr, int *value) {
    int *p = integerAddress(&comp->md, vr);
    if (!p) {
        logError(comp, "fmi2GetInteger: expected the value reference of an Integer variable but was %u (%s).",
                 (unsigned)vr, variableName(vr));
        return fmi2Error;
    }
    *value = *p;
    return fmi2OK;
}

fmi2Status setIntegerVariable(ModelInstance *comp, ValueReference vr, int value) {
    int *p = integerAddress(&comp->md, vr);
    if (!p) {
        logError(comp, "fmi2SetInteger: expected the value reference of an Integer parameter but was %u (%s).",
                 (unsigned)vr, variableName(vr));
        return fmi2Error;
    }
    *p = value;
    return fmi2OK;
}

fmi2Status getBooleanVariable(ModelInstance *comp, ValueReference vr, int *value) {
    const ModelData *md = &comp->md;
    switch (vr) {
        case vr_saturated_1: *value = isSaturated(md, 0); return fmi2OK;
        case vr_saturated_2: *value = isSaturated(md, 1); return fmi2OK;
        case vr_start_at_equilibrium: *value = md->start_at_equilibrium; return fmi2OK;
        default:
            logError(comp, "fmi2GetBoolean: expected the value reference of a Boolean variable but was %u (%s).",
                     (unsigned)vr, variableName(vr));
            return fmi2Error;
    }
}

fmi2Status setBooleanVariable(ModelInstance *comp, ValueReference vr, int value) {
    if (vr != vr_start_at_equilibrium) {
        logError(comp, "fmi2SetBoolean: expected the value reference of a Boolean parameter but was %u (%s).",
                 (unsigned)vr, variableName(vr));
        return fmi2Error;
    }
    comp->md.start_at_equilibrium = value != 0;
    return fmi2OK;
}

/* ---- equations ---- */

static void gravityTorque(const ModelData *md, const double q[N_JOINTS], double G[N_JOINTS]) {
    if (md->coupling) {
        const double c12 = cos(q[0] + q[1]);
        G[0] = (md->m[0] * md->lc[0] + md->m[1] * md->l[0]) * md->g * cos(q[0]) + md->m[1] * md->lc[1] * md->g * c12;
        G[1] = md->m[1] * md->lc[1] * md->g * c12;
    } else {
        G[0] = md->m[0] * md->g * md->lc[0] * cos(q[0]);
        G[1] = md->m[1] * md->g * md->lc[1] * cos(q[1]);
    }
}

int derivatives(const ModelData *md, const double tauApp[N_JOINTS], const double x[N_STATES], double dx[N_STATES]) {
    const double *q = x, *qd = x + 2, *qm = x + 4, *qmd = x + 6;
    double spring[N_JOINTS], rhs[N_JOINTS], G[N_JOINTS];
    int j;

    gravityTorque(md, q, G);
    for (j = 0; j < N_JOINTS; j++) {
        const double friction = md->fv[j] * qd[j] + md->fc[j] * tanh(qd[j] / md->fc_eps);
        spring[j] = md->K[j] * (md->r[j] * qm[j] - q[j]);
        rhs[j] = spring[j] + md->d_link[j] - G[j] - friction;
        dx[j] = qd[j];
        dx[4 + j] = qmd[j];
        dx[6 + j] = (tauApp[j] + md->d_motor[j] - md->B[j] * qmd[j] - md->r[j] * spring[j]) / md->J[j];
    }

    if (md->coupling) {
        const double c2 = cos(q[1]), s2 = sin(q[1]);
        const double m2l1lc2 = md->m[1] * md->l[0] * md->lc[1];
        const double D22 = md->I[1] + md->m[1] * md->lc[1] * md->lc[1];
        const double D12 = D22 + m2l1lc2 * c2;
        const double D11 = md->I[0] + md->m[0] * md->lc[0] * md->lc[0] + md->m[1] * md->l[0] * md->l[0] + D22 +
                           2.0 * m2l1lc2 * c2;
        const double h = m2l1lc2 * s2;
        const double det = D11 * D22 - D12 * D12;
        /* C(q, qd) qd moved to the right-hand side */
        rhs[0] += h * (2.0 * qd[0] * qd[1] + qd[1] * qd[1]);
        rhs[1] -= h * qd[0] * qd[0];
        if (!(det > 0.0)) return -1;
        dx[2] = (D22 * rhs[0] - D12 * rhs[1]) / det;
        dx[3] = (D11 * rhs[1] - D12 * rhs[0]) / det;
    } else {
        for (j = 0; j < N_JOINTS; j++) {
            const double Djj = md->I[j] + md->m[j] * md->lc[j] * md->lc[j];
            dx[2 + j] = rhs[j] / Djj;
        }
    }
    return 0;
}

/* ---- parameter checks, initial state, one communication step ---- */

#define REQUIRE(cond, ...)                \
    do {                                  \
        if (!(cond)) {                    \
            logError(comp, __VA_ARGS__);  \
            return fmi2Error;             \
        }                                 \
    } while (0)

fmi2Status validateParameters(ModelInstance *comp) {
    const ModelData *md = &comp->md;
    int j;
    for (j = 0; j < N_JOINTS; j++) {
        REQUIRE(md->K[j] > 0.0, "Expected K[%d] > 0 (joint stiffness) but was %g.", j + 1, md->K[j]);
        REQUIRE(md->J[j] > 0.0, "Expected J[%d] > 0 (motor inertia) but was %g.", j + 1, md->J[j]);
        REQUIRE(md->r[j] != 0.0, "Expected r[%d] != 0 (ratio in K (r qm - q)) but was %g.", j + 1, md->r[j]);
        REQUIRE(md->m[j] >= 0.0, "Expected m[%d] >= 0 (link mass) but was %g.", j + 1, md->m[j]);
        REQUIRE(md->I[j] >= 0.0, "Expected I[%d] >= 0 (link inertia) but was %g.", j + 1, md->I[j]);
        REQUIRE(md->B[j] >= 0.0, "Expected B[%d] >= 0 (motor damping) but was %g.", j + 1, md->B[j]);
        REQUIRE(md->fv[j] >= 0.0, "Expected fv[%d] >= 0 (viscous friction) but was %g.", j + 1, md->fv[j]);
        REQUIRE(md->fc[j] >= 0.0, "Expected fc[%d] >= 0 (Coulomb friction) but was %g.", j + 1, md->fc[j]);
    }
    REQUIRE(md->fc_eps > 0.0, "Expected fc_eps > 0 but was %g.", md->fc_eps);
    REQUIRE(md->tau_max > 0.0, "Expected tau_max > 0 but was %g.", md->tau_max);
    REQUIRE(md->h_max > 0.0, "Expected h_max > 0 but was %g.", md->h_max);
    REQUIRE(md->rtol > 0.0 && md->rtol < 1.0, "Expected 0 < rtol < 1 but was %g.", md->rtol);
    REQUIRE(md->coupling == 0 || md->coupling == 1, "Expected coupling = 0 or 1 but was %d.", md->coupling);
    REQUIRE(md->solver == 1 || md->solver == 2, "Expected solver = 1 (RK4) or 2 (Dormand-Prince) but was %d.",
            md->solver);

    if (md->coupling) {
        /* D(q) > 0 for every q2 iff D22 > 0 and min over q2 of det D = D22 (D11 - D22) - (m2 l1 lc2)^2 > 0,
         * with D11 taken without its cos q2 term */
        const double D22 = md->I[1] + md->m[1] * md->lc[1] * md->lc[1];
        const double D11flat = md->I[0] + md->m[0] * md->lc[0] * md->lc[0] + md->m[1] * md->l[0] * md->l[0] + D22;
        const double b = md->m[1] * md->l[0] * md->lc[1];
        const double minDet = D22 * (D11flat - D22) - b * b;
        REQUIRE(D22 > 0.0 && minDet > 0.0,
                "Expected the inertia matrix D(q) to be positive definite (D22 = I[2] + m[2] lc[2]^2 > 0 and "
                "min over q2 of det D(q) > 0) but found D22 = %g and min det D = %g.",
                D22, minDet);
    } else {
        for (j = 0; j < N_JOINTS; j++) {
            const double Djj = md->I[j] + md->m[j] * md->lc[j] * md->lc[j];
            REQUIRE(Djj > 0.0,
                    "Expected the inertia matrix D to be positive definite (D%d%d = I[%d] + m[%d] lc[%d]^2 > 0) "
                    "but found D%d%d = %g.",
                    j + 1, j + 1, j + 1, j + 1, j + 1, j + 1, j + 1, Djj);
        }
    }
    return fmi2OK;
}

fmi2Status initializeState(ModelInstance *comp) {
    ModelData *md = &comp->md;
    int j;
    if (validateParameters(comp) != fmi2OK) return fmi2Error;
    for (j = 0; j < N_JOINTS; j++) {
        md->x[j] = md->q0[j];
        md->x[2 + j] = md->qd0[j];
        md->x[4 + j] = md->qm0[j];
        md->x[6 + j] = md->qmd0[j];
    }
    if (md->start_at_equilibrium) {
        /* link side at rest: K (r qm - q) = G(q0) - d_link */
        double G[N_JOINTS];
        gravityTorque(md, md->q0, G);
        for (j = 0; j < N_JOINTS; j++) {
            md->x[4 + j] = (md->q0[j] + (G[j] - md->d_link[j]) / md->K[j]) / md->r[j];
        }
    }
    md->h_next = 0.0;
    comp->stateIsInitial = 1;
    return fmi2OK;
}

typedef struct {
    const ModelData *md;
    double tauApplied[N_JOINTS];
} RhsContext;

static int rhsAdapter(void *context, const double *x, double *dx) {
    const RhsContext *ctx = (const RhsContext *)context;
    return derivatives(ctx->md, ctx->tauApplied, x, dx);
}

fmi2Status advanceState(ModelInstance *comp, double stepSize) {
    ModelData *md = &comp->md;
    double x[N_STATES];
    double hNext = md->h_next;
    RhsContext ctx;
    SolverResult result;
    int i;

    ctx.md = md;
    ctx.tauApplied[0] = tauApplied(md, 0);
    ctx.tauApplied[1] = tauApplied(md, 1);
    /* work on a copy so a failed step leaves the last good state in place */
    memcpy(x, md->x, sizeof(x));
    if (md->solver == 1) {
        result = rk4Integrate(rhsAdapter, &ctx, x, N_STATES, stepSize, md->h_max);
    } else {
        result = dopri45Integrate(rhsAdapter, &ctx, x, N_STATES, stepSize, md->h_max, md->rtol, md->rtol, &hNext);
    }
    switch (result) {
        case SolverOk: break;
        case SolverRhsFailed:
            logError(comp, "Expected a finite state with positive definite D(q) during the step from t = %.16g "
                     "(q = [%g, %g]) but the integration produced a non-finite value or singular D(q).",
                     comp->time, md->x[0], md->x[1]);
            return fmi2Error;
        case SolverStepUnderflow:
            logError(comp, "Expected the adaptive step size to stay above 1e-14 of the step from t = %.16g "
                     "but it underflowed (rtol = %g too tight?).", comp->time, md->rtol);
            return fmi2Error;
        case SolverTooManySteps:
            logError(comp, "Expected at most 1000000 internal steps in the step from t = %.16g but needed more.",
                     comp->time);
            return fmi2Error;
    }
    for (i = 0; i < N_STATES; i++) {
        if (!isfinite(x[i])) {
            logError(comp, "Expected a finite state after the step from t = %.16g but state %d was %g.",
                     comp->time, i, x[i]);
            return fmi2Error;
        }
    }
    memcpy(md->x, x, sizeof(x));
    md->h_next = hNext;
    return fmi2OK;
}
