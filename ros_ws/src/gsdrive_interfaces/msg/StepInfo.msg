# What one simulator step did, term by term (the reward is their weighted sum).
# Simulation time after the step.
builtin_interfaces/Time stamp
uint32 step_index
# Weighted reward terms (already multiplied by their config weights).
float64 reward_survival
float64 reward_progress
float64 reward_collision_dynamic
float64 reward_collision_static
float64 reward_off_road
float64 reward_comfort
# Completion bonus, leaving the route (off_route), lane deviation and heading terms.
float64 reward_completion
float64 reward_off_route
float64 reward_deviation
float64 reward_heading
# Events and measurements of the step.
bool collided_dynamic
bool collided_static
bool off_road
# More than the reward's max deviation from the route / facing away from it (both end
# the episode).
bool deviated
bool wrong_way
bool route_complete
bool time_limit
# Route progress of this step [m] and in total [m].
float64 progress_m
float64 route_progress_m
# Signed lateral offset from the route (left positive) [m] and heading error [rad].
float64 lateral_offset_m
float64 heading_error_rad
