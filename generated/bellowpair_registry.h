/* bellowpair_registry.h: the generated functions, for the extension.
 * Written by bellowpair.codegen.generate; do not edit. */
#ifndef BELLOWPAIR_REGISTRY_H
#define BELLOWPAIR_REGISTRY_H
#include "bellowpair_gen.h"
#define BP_MODEL_HASH "01500a2bf4c234b5bb1e5c689a5a4325aa93bf5663c3327062713fe2a4269544"
#define BP_CASADI_VERSION "3.8.2"
#define BP_MODEL_NAME "paper_bellows"
#define BP_N_ACT 2 /* actuators: P1..P2, U1..U2 */
#define BP_N_PARAMS 16
#define BP_N_FUNCTIONS 15
/* Ports of each function (BP_N_IN_<name>, BP_N_OUT_<name>) and the largest counts,
 * for arrays sized at compile time; work sizes: CasADi's <c_symbol>_SZ_* macros. */
#define BP_N_IN_controller 7
#define BP_N_OUT_controller 4
#define BP_N_IN_controller_matching 7
#define BP_N_OUT_controller_matching 4
#define BP_N_IN_controller_printed 7
#define BP_N_OUT_controller_printed 4
#define BP_N_IN_plant 8
#define BP_N_OUT_plant 4
#define BP_N_IN_closed_loop 11
#define BP_N_OUT_closed_loop 5
#define BP_N_IN_geometry 2
#define BP_N_OUT_geometry 5
#define BP_N_IN_stepper_min_jerk 5
#define BP_N_OUT_stepper_min_jerk 1
#define BP_N_IN_stepper_gain 5
#define BP_N_OUT_stepper_gain 1
#define BP_N_IN_controller_cocontraction 9
#define BP_N_OUT_controller_cocontraction 4
#define BP_N_IN_controller_floor 10
#define BP_N_OUT_controller_floor 4
#define BP_N_IN_cycle 40
#define BP_N_OUT_cycle 23
#define BP_N_IN_cycle_matching 40
#define BP_N_OUT_cycle_matching 23
#define BP_N_IN_cycle_printed 40
#define BP_N_OUT_cycle_printed 23
#define BP_N_IN_cycle_cocontraction 42
#define BP_N_OUT_cycle_cocontraction 23
#define BP_N_IN_cycle_floor 43
#define BP_N_OUT_cycle_floor 23
#define BP_MAX_N_IN 43
#define BP_MAX_N_OUT 23
/* X(name, c_symbol, n_in, n_out, params_index or -1) */
#define BP_FUNCTION_TABLE(X) \
  X(controller, bp_controller, 7, 4, 6) \
  X(controller_matching, bp_controller_matching, 7, 4, 6) \
  X(controller_printed, bp_controller_printed, 7, 4, 6) \
  X(plant, bp_plant, 8, 4, 7) \
  X(closed_loop, bp_closed_loop, 11, 5, 10) \
  X(geometry, bp_geometry, 2, 5, 1) \
  X(stepper_min_jerk, bp_stepper_min_jerk, 5, 1, -1) \
  X(stepper_gain, bp_stepper_gain, 5, 1, -1) \
  X(controller_cocontraction, bp_controller_cocontraction, 9, 4, 8) \
  X(controller_floor, bp_controller_floor, 10, 4, 9) \
  X(cycle, bp_cycle, 40, 23, 39) \
  X(cycle_matching, bp_cycle_matching, 40, 23, 39) \
  X(cycle_printed, bp_cycle_printed, 40, 23, 39) \
  X(cycle_cocontraction, bp_cycle_cocontraction, 42, 23, 41) \
  X(cycle_floor, bp_cycle_floor, 43, 23, 42) \

#endif
