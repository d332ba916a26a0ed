/*
 * FJRPlant: two-joint flexible-joint robot, FMI 2.0 Co-Simulation.
 *
 * This file is the ONE table of the FMU's variables. The C enum of value references below is
 * generated from it by the preprocessor, and fmu_plant/build.py parses the same rows to write
 * modelDescription.xml. A value reference is the row's ordinal (0, 1, 2, ...).
 *
 * Row format (one X(...) per line, fields separated by commas, strings without commas):
 *   X(id, "fmi name", type, causality, variability, start, "unit", "description")
 *   type        Real | Integer | Boolean
 *   causality   input | output | parameter
 *   variability continuous | discrete | fixed
 *   start       C number literal (Boolean: 0 or 1); ignored for outputs (initial="calculated")
 *   unit        "" for none
 */
#ifndef FJR_CONFIG_H
#define FJR_CONFIG_H

#define MODEL_IDENTIFIER FJRPlant
#define MODEL_IDENTIFIER_STRING "FJRPlant"
#define INSTANTIATION_TOKEN "{5b0c8f2e-7d4a-4c1e-9a63-2f1d0e8b7c41}"
#define N_JOINTS 2
#define N_STATES 8

/* clang-format off */
#define FJR_VARIABLES(X) \
X(tau_1,         "tau[1]",         Real,    input,     continuous, 0.0,    "N.m",       "Motor torque command reaching motor 1 (clamped to +-tau_max)") \
X(tau_2,         "tau[2]",         Real,    input,     continuous, 0.0,    "N.m",       "Motor torque command reaching motor 2 (clamped to +-tau_max)") \
X(d_link_1,      "d_link[1]",      Real,    input,     continuous, 0.0,    "N.m",       "External disturbance torque on link 1") \
X(d_link_2,      "d_link[2]",      Real,    input,     continuous, 0.0,    "N.m",       "External disturbance torque on link 2") \
X(d_motor_1,     "d_motor[1]",     Real,    input,     continuous, 0.0,    "N.m",       "External disturbance torque on motor 1") \
X(d_motor_2,     "d_motor[2]",     Real,    input,     continuous, 0.0,    "N.m",       "External disturbance torque on motor 2") \
X(q_1,           "q[1]",           Real,    output,    continuous, 0.0,    "rad",       "Link angle 1 from the horizontal") \
X(q_2,           "q[2]",           Real,    output,    continuous, 0.0,    "rad",       "Link angle 2 (relative to link 1 when coupling = 1)") \
X(qd_1,          "qd[1]",          Real,    output,    continuous, 0.0,    "rad/s",     "Link angular velocity 1") \
X(qd_2,          "qd[2]",          Real,    output,    continuous, 0.0,    "rad/s",     "Link angular velocity 2") \
X(qm_1,          "qm[1]",          Real,    output,    continuous, 0.0,    "rad",       "Motor angle 1") \
X(qm_2,          "qm[2]",          Real,    output,    continuous, 0.0,    "rad",       "Motor angle 2") \
X(qmd_1,         "qmd[1]",         Real,    output,    continuous, 0.0,    "rad/s",     "Motor angular velocity 1") \
X(qmd_2,         "qmd[2]",         Real,    output,    continuous, 0.0,    "rad/s",     "Motor angular velocity 2") \
X(tau_applied_1, "tau_applied[1]", Real,    output,    continuous, 0.0,    "N.m",       "Torque applied by motor 1: clamp(tau[1], -tau_max, tau_max)") \
X(tau_applied_2, "tau_applied[2]", Real,    output,    continuous, 0.0,    "N.m",       "Torque applied by motor 2: clamp(tau[2], -tau_max, tau_max)") \
X(tau_spring_1,  "tau_spring[1]",  Real,    output,    continuous, 0.0,    "N.m",       "Joint spring torque K1 (r1 qm1 - q1)") \
X(tau_spring_2,  "tau_spring[2]",  Real,    output,    continuous, 0.0,    "N.m",       "Joint spring torque K2 (r2 qm2 - q2)") \
X(saturated_1,   "saturated[1]",   Boolean, output,    discrete,   0,      "",          "True when tau[1] is clamped") \
X(saturated_2,   "saturated[2]",   Boolean, output,    discrete,   0,      "",          "True when tau[2] is clamped") \
X(m_1,           "m[1]",           Real,    parameter, fixed,      2.0,    "kg",        "Mass of link 1") \
X(m_2,           "m[2]",           Real,    parameter, fixed,      1.0,    "kg",        "Mass of link 2") \
X(l_1,           "l[1]",           Real,    parameter, fixed,      0.5,    "m",         "Length of link 1") \
X(l_2,           "l[2]",           Real,    parameter, fixed,      0.5,    "m",         "Length of link 2") \
X(lc_1,          "lc[1]",          Real,    parameter, fixed,      0.25,   "m",         "Joint 1 to centre of mass of link 1") \
X(lc_2,          "lc[2]",          Real,    parameter, fixed,      0.25,   "m",         "Joint 2 to centre of mass of link 2") \
X(I_1,           "I[1]",           Real,    parameter, fixed,      0.04,   "kg.m2",     "Inertia of link 1 about its centre of mass") \
X(I_2,           "I[2]",           Real,    parameter, fixed,      0.02,   "kg.m2",     "Inertia of link 2 about its centre of mass") \
X(g,             "g",              Real,    parameter, fixed,      9.81,   "m/s2",      "Gravitational acceleration") \
X(K_1,           "K[1]",           Real,    parameter, fixed,      200.0,  "N.m/rad",   "Joint stiffness 1 (must be > 0)") \
X(K_2,           "K[2]",           Real,    parameter, fixed,      150.0,  "N.m/rad",   "Joint stiffness 2 (must be > 0)") \
X(J_1,           "J[1]",           Real,    parameter, fixed,      0.1,    "kg.m2",     "Motor inertia 1 (must be > 0)") \
X(J_2,           "J[2]",           Real,    parameter, fixed,      0.05,   "kg.m2",     "Motor inertia 2 (must be > 0)") \
X(B_1,           "B[1]",           Real,    parameter, fixed,      0.05,   "N.m.s/rad", "Motor viscous damping 1") \
X(B_2,           "B[2]",           Real,    parameter, fixed,      0.05,   "N.m.s/rad", "Motor viscous damping 2") \
X(r_1,           "r[1]",           Real,    parameter, fixed,      1.0,    "",          "Ratio r1 in the spring K1 (r1 qm1 - q1) (must be != 0)") \
X(r_2,           "r[2]",           Real,    parameter, fixed,      1.0,    "",          "Ratio r2 in the spring K2 (r2 qm2 - q2) (must be != 0)") \
X(fv_1,          "fv[1]",          Real,    parameter, fixed,      0.02,   "N.m.s/rad", "Link viscous friction 1") \
X(fv_2,          "fv[2]",          Real,    parameter, fixed,      0.02,   "N.m.s/rad", "Link viscous friction 2") \
X(fc_1,          "fc[1]",          Real,    parameter, fixed,      0.05,   "N.m",       "Link Coulomb friction 1 (smoothed by tanh)") \
X(fc_2,          "fc[2]",          Real,    parameter, fixed,      0.05,   "N.m",       "Link Coulomb friction 2 (smoothed by tanh)") \
X(fc_eps,        "fc_eps",         Real,    parameter, fixed,      0.05,   "rad/s",     "Velocity scale of the Coulomb smoothing tanh(qd/fc_eps) (must be > 0)") \
X(tau_max,       "tau_max",        Real,    parameter, fixed,      50.0,   "N.m",       "Motor torque limit (must be > 0)") \
X(coupling,      "coupling",       Integer, parameter, fixed,      1,      "",          "1: planar two-link arm; 0: two decoupled single-link joints") \
X(q0_1,          "q0[1]",          Real,    parameter, fixed,      0.3,    "rad",       "Initial link angle 1") \
X(q0_2,          "q0[2]",          Real,    parameter, fixed,      0.6,    "rad",       "Initial link angle 2") \
X(qd0_1,         "qd0[1]",         Real,    parameter, fixed,      0.0,    "rad/s",     "Initial link velocity 1") \
X(qd0_2,         "qd0[2]",         Real,    parameter, fixed,      0.0,    "rad/s",     "Initial link velocity 2") \
X(qm0_1,         "qm0[1]",         Real,    parameter, fixed,      0.0,    "rad",       "Initial motor angle 1 (ignored when start_at_equilibrium)") \
X(qm0_2,         "qm0[2]",         Real,    parameter, fixed,      0.0,    "rad",       "Initial motor angle 2 (ignored when start_at_equilibrium)") \
X(qmd0_1,        "qmd0[1]",        Real,    parameter, fixed,      0.0,    "rad/s",     "Initial motor velocity 1") \
X(qmd0_2,        "qmd0[2]",        Real,    parameter, fixed,      0.0,    "rad/s",     "Initial motor velocity 2") \
X(start_at_equilibrium, "start_at_equilibrium", Boolean, parameter, fixed, 1, "",       "Choose qm0 so the springs hold the links still at q0") \
X(h_max,         "h_max",          Real,    parameter, fixed,      1e-3,   "s",         "Largest internal integrator step (must be > 0)") \
X(solver,        "solver",         Integer, parameter, fixed,      2,      "",          "Internal integrator: 1 fixed-step RK4 at h_max, 2 Dormand-Prince 5(4) with error control") \
X(rtol,          "rtol",           Real,    parameter, fixed,      1e-10,  "",          "Relative error tolerance of solver 2 (absolute tolerance = rtol * 1 rad)")
/* clang-format on */

#define FJR_VR_ENUM_ENTRY(id, name, type, causality, variability, start, unit, description) vr_##id,

typedef enum { FJR_VARIABLES(FJR_VR_ENUM_ENTRY) N_VARIABLES } ValueReference;

#endif /* FJR_CONFIG_H */
