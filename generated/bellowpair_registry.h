/* bellowpair_registry.h: the generated functions, for the extension.
 * Written by bellowpair.codegen.generate; do not edit. */
#ifndef BELLOWPAIR_REGISTRY_H
#define BELLOWPAIR_REGISTRY_H
#include "bellowpair_gen.h"
#define BP_MODEL_HASH "c2bd0fd37c7ec3f3b584c2cf9964388dcc938450d244280fb7eb87d40aa11537"
#define BP_CASADI_VERSION "3.8.2"
#define BP_N_PARAMS 16
#define BP_N_FUNCTIONS 8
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

#endif
