from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Dtype(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    DTYPE_UNSPECIFIED: _ClassVar[Dtype]
    DTYPE_FLOAT32: _ClassVar[Dtype]
    DTYPE_FLOAT64: _ClassVar[Dtype]
    DTYPE_BOOL: _ClassVar[Dtype]
    DTYPE_UINT64: _ClassVar[Dtype]

class Robot(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    ROBOT_UNSPECIFIED: _ClassVar[Robot]
    ROBOT_HOPPER: _ClassVar[Robot]
    ROBOT_BIPED: _ClassVar[Robot]

class AutoresetMode(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    AUTORESET_MODE_UNSPECIFIED: _ClassVar[AutoresetMode]
    AUTORESET_MODE_NEXT_STEP: _ClassVar[AutoresetMode]
    AUTORESET_MODE_SAME_STEP: _ClassVar[AutoresetMode]
    AUTORESET_MODE_DISABLED: _ClassVar[AutoresetMode]

class ActuationMode(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    ACTUATION_MODE_UNSPECIFIED: _ClassVar[ActuationMode]
    ACTUATION_MODE_DC_MOTOR: _ClassVar[ActuationMode]
    ACTUATION_MODE_IDEAL: _ClassVar[ActuationMode]

class LegConfiguration(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    LEG_CONFIGURATION_UNSPECIFIED: _ClassVar[LegConfiguration]
    LEG_CONFIGURATION_SERIES: _ClassVar[LegConfiguration]
    LEG_CONFIGURATION_SERIES_PARALLEL: _ClassVar[LegConfiguration]

class GroundPreset(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    GROUND_PRESET_UNSPECIFIED: _ClassVar[GroundPreset]
    GROUND_PRESET_EXPERIMENT_1: _ClassVar[GroundPreset]
    GROUND_PRESET_EXPERIMENT_2: _ClassVar[GroundPreset]

class Divergence(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    DIVERGENCE_UNSPECIFIED: _ClassVar[Divergence]
    DIVERGENCE_STATE: _ClassVar[Divergence]
    DIVERGENCE_STATISTICS: _ClassVar[Divergence]
    DIVERGENCE_RETURNED_COPPER: _ClassVar[Divergence]
    DIVERGENCE_RETURNED_MOTOR_VISCOUS: _ClassVar[Divergence]
    DIVERGENCE_RETURNED_TRANSMISSION: _ClassVar[Divergence]
    DIVERGENCE_RETURNED_LEG_DAMPER: _ClassVar[Divergence]
    DIVERGENCE_RETURNED_STOPS: _ClassVar[Divergence]
    DIVERGENCE_RETURNED_GROUND_NORMAL: _ClassVar[Divergence]
    DIVERGENCE_RETURNED_FRICTION: _ClassVar[Divergence]
    DIVERGENCE_STOP_OVERRUN: _ClassVar[Divergence]
DTYPE_UNSPECIFIED: Dtype
DTYPE_FLOAT32: Dtype
DTYPE_FLOAT64: Dtype
DTYPE_BOOL: Dtype
DTYPE_UINT64: Dtype
ROBOT_UNSPECIFIED: Robot
ROBOT_HOPPER: Robot
ROBOT_BIPED: Robot
AUTORESET_MODE_UNSPECIFIED: AutoresetMode
AUTORESET_MODE_NEXT_STEP: AutoresetMode
AUTORESET_MODE_SAME_STEP: AutoresetMode
AUTORESET_MODE_DISABLED: AutoresetMode
ACTUATION_MODE_UNSPECIFIED: ActuationMode
ACTUATION_MODE_DC_MOTOR: ActuationMode
ACTUATION_MODE_IDEAL: ActuationMode
LEG_CONFIGURATION_UNSPECIFIED: LegConfiguration
LEG_CONFIGURATION_SERIES: LegConfiguration
LEG_CONFIGURATION_SERIES_PARALLEL: LegConfiguration
GROUND_PRESET_UNSPECIFIED: GroundPreset
GROUND_PRESET_EXPERIMENT_1: GroundPreset
GROUND_PRESET_EXPERIMENT_2: GroundPreset
DIVERGENCE_UNSPECIFIED: Divergence
DIVERGENCE_STATE: Divergence
DIVERGENCE_STATISTICS: Divergence
DIVERGENCE_RETURNED_COPPER: Divergence
DIVERGENCE_RETURNED_MOTOR_VISCOUS: Divergence
DIVERGENCE_RETURNED_TRANSMISSION: Divergence
DIVERGENCE_RETURNED_LEG_DAMPER: Divergence
DIVERGENCE_RETURNED_STOPS: Divergence
DIVERGENCE_RETURNED_GROUND_NORMAL: Divergence
DIVERGENCE_RETURNED_FRICTION: Divergence
DIVERGENCE_STOP_OVERRUN: Divergence

class Tensor(_message.Message):
    __slots__ = ("dtype", "shape", "data")
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    dtype: Dtype
    shape: _containers.RepeatedScalarFieldContainer[int]
    data: bytes
    def __init__(self, dtype: _Optional[_Union[Dtype, str]] = ..., shape: _Optional[_Iterable[int]] = ..., data: _Optional[bytes] = ...) -> None: ...

class TensorSpec(_message.Message):
    __slots__ = ("name", "dtype", "shape", "entry_names", "lower", "upper")
    NAME_FIELD_NUMBER: _ClassVar[int]
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    ENTRY_NAMES_FIELD_NUMBER: _ClassVar[int]
    LOWER_FIELD_NUMBER: _ClassVar[int]
    UPPER_FIELD_NUMBER: _ClassVar[int]
    name: str
    dtype: Dtype
    shape: _containers.RepeatedScalarFieldContainer[int]
    entry_names: _containers.RepeatedScalarFieldContainer[str]
    lower: _containers.RepeatedScalarFieldContainer[float]
    upper: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, name: _Optional[str] = ..., dtype: _Optional[_Union[Dtype, str]] = ..., shape: _Optional[_Iterable[int]] = ..., entry_names: _Optional[_Iterable[str]] = ..., lower: _Optional[_Iterable[float]] = ..., upper: _Optional[_Iterable[float]] = ...) -> None: ...

class Range(_message.Message):
    __slots__ = ("low", "high")
    LOW_FIELD_NUMBER: _ClassVar[int]
    HIGH_FIELD_NUMBER: _ClassVar[int]
    low: float
    high: float
    def __init__(self, low: _Optional[float] = ..., high: _Optional[float] = ...) -> None: ...

class EnvConfig(_message.Message):
    __slots__ = ("actuation", "leg_configuration", "ground", "timing", "task", "randomization", "mechanics")
    ACTUATION_FIELD_NUMBER: _ClassVar[int]
    LEG_CONFIGURATION_FIELD_NUMBER: _ClassVar[int]
    GROUND_FIELD_NUMBER: _ClassVar[int]
    TIMING_FIELD_NUMBER: _ClassVar[int]
    TASK_FIELD_NUMBER: _ClassVar[int]
    RANDOMIZATION_FIELD_NUMBER: _ClassVar[int]
    MECHANICS_FIELD_NUMBER: _ClassVar[int]
    actuation: ActuationMode
    leg_configuration: LegConfiguration
    ground: Ground
    timing: Timing
    task: Task
    randomization: Randomization
    mechanics: Mechanics
    def __init__(self, actuation: _Optional[_Union[ActuationMode, str]] = ..., leg_configuration: _Optional[_Union[LegConfiguration, str]] = ..., ground: _Optional[_Union[Ground, _Mapping]] = ..., timing: _Optional[_Union[Timing, _Mapping]] = ..., task: _Optional[_Union[Task, _Mapping]] = ..., randomization: _Optional[_Union[Randomization, _Mapping]] = ..., mechanics: _Optional[_Union[Mechanics, _Mapping]] = ...) -> None: ...

class Ground(_message.Message):
    __slots__ = ("preset", "models")
    PRESET_FIELD_NUMBER: _ClassVar[int]
    MODELS_FIELD_NUMBER: _ClassVar[int]
    preset: GroundPreset
    models: GroundModels
    def __init__(self, preset: _Optional[_Union[GroundPreset, str]] = ..., models: _Optional[_Union[GroundModels, _Mapping]] = ...) -> None: ...

class GroundModels(_message.Message):
    __slots__ = ("normal", "friction")
    NORMAL_FIELD_NUMBER: _ClassVar[int]
    FRICTION_FIELD_NUMBER: _ClassVar[int]
    normal: NormalModel
    friction: FrictionModel
    def __init__(self, normal: _Optional[_Union[NormalModel, _Mapping]] = ..., friction: _Optional[_Union[FrictionModel, _Mapping]] = ...) -> None: ...

class NormalModel(_message.Message):
    __slots__ = ("linear", "hertz", "hunt_crossley", "double_state")
    LINEAR_FIELD_NUMBER: _ClassVar[int]
    HERTZ_FIELD_NUMBER: _ClassVar[int]
    HUNT_CROSSLEY_FIELD_NUMBER: _ClassVar[int]
    DOUBLE_STATE_FIELD_NUMBER: _ClassVar[int]
    linear: LinearNormal
    hertz: HertzNormal
    hunt_crossley: HuntCrossleyNormal
    double_state: DoubleStateNormal
    def __init__(self, linear: _Optional[_Union[LinearNormal, _Mapping]] = ..., hertz: _Optional[_Union[HertzNormal, _Mapping]] = ..., hunt_crossley: _Optional[_Union[HuntCrossleyNormal, _Mapping]] = ..., double_state: _Optional[_Union[DoubleStateNormal, _Mapping]] = ...) -> None: ...

class LinearNormal(_message.Message):
    __slots__ = ("stiffness", "damping")
    STIFFNESS_FIELD_NUMBER: _ClassVar[int]
    DAMPING_FIELD_NUMBER: _ClassVar[int]
    stiffness: float
    damping: float
    def __init__(self, stiffness: _Optional[float] = ..., damping: _Optional[float] = ...) -> None: ...

class HertzNormal(_message.Message):
    __slots__ = ("stiffness", "exponent")
    STIFFNESS_FIELD_NUMBER: _ClassVar[int]
    EXPONENT_FIELD_NUMBER: _ClassVar[int]
    stiffness: float
    exponent: float
    def __init__(self, stiffness: _Optional[float] = ..., exponent: _Optional[float] = ...) -> None: ...

class HuntCrossleyNormal(_message.Message):
    __slots__ = ("stiffness", "damping", "stiffness_exponent", "damping_exponent", "rate_exponent")
    STIFFNESS_FIELD_NUMBER: _ClassVar[int]
    DAMPING_FIELD_NUMBER: _ClassVar[int]
    STIFFNESS_EXPONENT_FIELD_NUMBER: _ClassVar[int]
    DAMPING_EXPONENT_FIELD_NUMBER: _ClassVar[int]
    RATE_EXPONENT_FIELD_NUMBER: _ClassVar[int]
    stiffness: float
    damping: float
    stiffness_exponent: float
    damping_exponent: float
    rate_exponent: float
    def __init__(self, stiffness: _Optional[float] = ..., damping: _Optional[float] = ..., stiffness_exponent: _Optional[float] = ..., damping_exponent: _Optional[float] = ..., rate_exponent: _Optional[float] = ...) -> None: ...

class DoubleStateNormal(_message.Message):
    __slots__ = ("k1", "k2", "damping")
    K1_FIELD_NUMBER: _ClassVar[int]
    K2_FIELD_NUMBER: _ClassVar[int]
    DAMPING_FIELD_NUMBER: _ClassVar[int]
    k1: float
    k2: float
    damping: float
    def __init__(self, k1: _Optional[float] = ..., k2: _Optional[float] = ..., damping: _Optional[float] = ...) -> None: ...

class FrictionModel(_message.Message):
    __slots__ = ("coulomb", "stribeck", "double_state", "dahl", "lugre", "bliman_sorine")
    COULOMB_FIELD_NUMBER: _ClassVar[int]
    STRIBECK_FIELD_NUMBER: _ClassVar[int]
    DOUBLE_STATE_FIELD_NUMBER: _ClassVar[int]
    DAHL_FIELD_NUMBER: _ClassVar[int]
    LUGRE_FIELD_NUMBER: _ClassVar[int]
    BLIMAN_SORINE_FIELD_NUMBER: _ClassVar[int]
    coulomb: CoulombFriction
    stribeck: StribeckFriction
    double_state: DoubleStateFriction
    dahl: DahlFriction
    lugre: LuGreFriction
    bliman_sorine: BlimanSorineFriction
    def __init__(self, coulomb: _Optional[_Union[CoulombFriction, _Mapping]] = ..., stribeck: _Optional[_Union[StribeckFriction, _Mapping]] = ..., double_state: _Optional[_Union[DoubleStateFriction, _Mapping]] = ..., dahl: _Optional[_Union[DahlFriction, _Mapping]] = ..., lugre: _Optional[_Union[LuGreFriction, _Mapping]] = ..., bliman_sorine: _Optional[_Union[BlimanSorineFriction, _Mapping]] = ...) -> None: ...

class CoulombFriction(_message.Message):
    __slots__ = ("mu_c", "sigma", "v_reg")
    MU_C_FIELD_NUMBER: _ClassVar[int]
    SIGMA_FIELD_NUMBER: _ClassVar[int]
    V_REG_FIELD_NUMBER: _ClassVar[int]
    mu_c: float
    sigma: float
    v_reg: float
    def __init__(self, mu_c: _Optional[float] = ..., sigma: _Optional[float] = ..., v_reg: _Optional[float] = ...) -> None: ...

class StribeckFriction(_message.Message):
    __slots__ = ("mu_c", "mu_s", "v_s", "sigma", "v_stick", "k_stick", "b_stick")
    MU_C_FIELD_NUMBER: _ClassVar[int]
    MU_S_FIELD_NUMBER: _ClassVar[int]
    V_S_FIELD_NUMBER: _ClassVar[int]
    SIGMA_FIELD_NUMBER: _ClassVar[int]
    V_STICK_FIELD_NUMBER: _ClassVar[int]
    K_STICK_FIELD_NUMBER: _ClassVar[int]
    B_STICK_FIELD_NUMBER: _ClassVar[int]
    mu_c: float
    mu_s: float
    v_s: float
    sigma: float
    v_stick: float
    k_stick: float
    b_stick: float
    def __init__(self, mu_c: _Optional[float] = ..., mu_s: _Optional[float] = ..., v_s: _Optional[float] = ..., sigma: _Optional[float] = ..., v_stick: _Optional[float] = ..., k_stick: _Optional[float] = ..., b_stick: _Optional[float] = ...) -> None: ...

class DoubleStateFriction(_message.Message):
    __slots__ = ("stiffness", "damping", "mu_c")
    STIFFNESS_FIELD_NUMBER: _ClassVar[int]
    DAMPING_FIELD_NUMBER: _ClassVar[int]
    MU_C_FIELD_NUMBER: _ClassVar[int]
    stiffness: float
    damping: float
    mu_c: float
    def __init__(self, stiffness: _Optional[float] = ..., damping: _Optional[float] = ..., mu_c: _Optional[float] = ...) -> None: ...

class DahlFriction(_message.Message):
    __slots__ = ("sigma0", "mu_c")
    SIGMA0_FIELD_NUMBER: _ClassVar[int]
    MU_C_FIELD_NUMBER: _ClassVar[int]
    sigma0: float
    mu_c: float
    def __init__(self, sigma0: _Optional[float] = ..., mu_c: _Optional[float] = ...) -> None: ...

class LuGreFriction(_message.Message):
    __slots__ = ("sigma0", "sigma1", "sigma2", "mu_c", "mu_s", "v_s")
    SIGMA0_FIELD_NUMBER: _ClassVar[int]
    SIGMA1_FIELD_NUMBER: _ClassVar[int]
    SIGMA2_FIELD_NUMBER: _ClassVar[int]
    MU_C_FIELD_NUMBER: _ClassVar[int]
    MU_S_FIELD_NUMBER: _ClassVar[int]
    V_S_FIELD_NUMBER: _ClassVar[int]
    sigma0: float
    sigma1: float
    sigma2: float
    mu_c: float
    mu_s: float
    v_s: float
    def __init__(self, sigma0: _Optional[float] = ..., sigma1: _Optional[float] = ..., sigma2: _Optional[float] = ..., mu_c: _Optional[float] = ..., mu_s: _Optional[float] = ..., v_s: _Optional[float] = ...) -> None: ...

class BlimanSorineFriction(_message.Message):
    __slots__ = ("f_k", "s_p")
    F_K_FIELD_NUMBER: _ClassVar[int]
    S_P_FIELD_NUMBER: _ClassVar[int]
    f_k: float
    s_p: float
    def __init__(self, f_k: _Optional[float] = ..., s_p: _Optional[float] = ...) -> None: ...

class Timing(_message.Message):
    __slots__ = ("substep", "control_tick", "env_step")
    SUBSTEP_FIELD_NUMBER: _ClassVar[int]
    CONTROL_TICK_FIELD_NUMBER: _ClassVar[int]
    ENV_STEP_FIELD_NUMBER: _ClassVar[int]
    substep: float
    control_tick: float
    env_step: float
    def __init__(self, substep: _Optional[float] = ..., control_tick: _Optional[float] = ..., env_step: _Optional[float] = ...) -> None: ...

class Task(_message.Message):
    __slots__ = ("healthy_bonus", "energy_weight", "tracking_weight", "episode_steps", "reset_height", "reset_speed", "reset_noise", "max_pitch", "speed_command", "height_command", "height_weight", "attitude_weight", "fall_penalty")
    HEALTHY_BONUS_FIELD_NUMBER: _ClassVar[int]
    ENERGY_WEIGHT_FIELD_NUMBER: _ClassVar[int]
    TRACKING_WEIGHT_FIELD_NUMBER: _ClassVar[int]
    EPISODE_STEPS_FIELD_NUMBER: _ClassVar[int]
    RESET_HEIGHT_FIELD_NUMBER: _ClassVar[int]
    RESET_SPEED_FIELD_NUMBER: _ClassVar[int]
    RESET_NOISE_FIELD_NUMBER: _ClassVar[int]
    MAX_PITCH_FIELD_NUMBER: _ClassVar[int]
    SPEED_COMMAND_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_COMMAND_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_WEIGHT_FIELD_NUMBER: _ClassVar[int]
    ATTITUDE_WEIGHT_FIELD_NUMBER: _ClassVar[int]
    FALL_PENALTY_FIELD_NUMBER: _ClassVar[int]
    healthy_bonus: float
    energy_weight: float
    tracking_weight: float
    episode_steps: int
    reset_height: float
    reset_speed: float
    reset_noise: float
    max_pitch: float
    speed_command: Range
    height_command: Range
    height_weight: float
    attitude_weight: float
    fall_penalty: float
    def __init__(self, healthy_bonus: _Optional[float] = ..., energy_weight: _Optional[float] = ..., tracking_weight: _Optional[float] = ..., episode_steps: _Optional[int] = ..., reset_height: _Optional[float] = ..., reset_speed: _Optional[float] = ..., reset_noise: _Optional[float] = ..., max_pitch: _Optional[float] = ..., speed_command: _Optional[_Union[Range, _Mapping]] = ..., height_command: _Optional[_Union[Range, _Mapping]] = ..., height_weight: _Optional[float] = ..., attitude_weight: _Optional[float] = ..., fall_penalty: _Optional[float] = ...) -> None: ...

class Randomization(_message.Message):
    __slots__ = ("ground_stiffness", "ground_friction", "mass", "motor_resistance")
    GROUND_STIFFNESS_FIELD_NUMBER: _ClassVar[int]
    GROUND_FRICTION_FIELD_NUMBER: _ClassVar[int]
    MASS_FIELD_NUMBER: _ClassVar[int]
    MOTOR_RESISTANCE_FIELD_NUMBER: _ClassVar[int]
    ground_stiffness: Range
    ground_friction: Range
    mass: Range
    motor_resistance: Range
    def __init__(self, ground_stiffness: _Optional[_Union[Range, _Mapping]] = ..., ground_friction: _Optional[_Union[Range, _Mapping]] = ..., mass: _Optional[_Union[Range, _Mapping]] = ..., motor_resistance: _Optional[_Union[Range, _Mapping]] = ...) -> None: ...

class Mechanics(_message.Message):
    __slots__ = ("body_mass", "body_inertia", "hip_mass", "leg_mass", "leg_spring_stiffness", "leg_spring_damping", "hip_gear_ratio", "leg_screw_lead", "hip_motor_resistance", "leg_motor_resistance", "supply_voltage", "ideal_hip_torque", "ideal_leg_force", "gravity")
    BODY_MASS_FIELD_NUMBER: _ClassVar[int]
    BODY_INERTIA_FIELD_NUMBER: _ClassVar[int]
    HIP_MASS_FIELD_NUMBER: _ClassVar[int]
    LEG_MASS_FIELD_NUMBER: _ClassVar[int]
    LEG_SPRING_STIFFNESS_FIELD_NUMBER: _ClassVar[int]
    LEG_SPRING_DAMPING_FIELD_NUMBER: _ClassVar[int]
    HIP_GEAR_RATIO_FIELD_NUMBER: _ClassVar[int]
    LEG_SCREW_LEAD_FIELD_NUMBER: _ClassVar[int]
    HIP_MOTOR_RESISTANCE_FIELD_NUMBER: _ClassVar[int]
    LEG_MOTOR_RESISTANCE_FIELD_NUMBER: _ClassVar[int]
    SUPPLY_VOLTAGE_FIELD_NUMBER: _ClassVar[int]
    IDEAL_HIP_TORQUE_FIELD_NUMBER: _ClassVar[int]
    IDEAL_LEG_FORCE_FIELD_NUMBER: _ClassVar[int]
    GRAVITY_FIELD_NUMBER: _ClassVar[int]
    body_mass: float
    body_inertia: float
    hip_mass: float
    leg_mass: float
    leg_spring_stiffness: float
    leg_spring_damping: float
    hip_gear_ratio: float
    leg_screw_lead: float
    hip_motor_resistance: float
    leg_motor_resistance: float
    supply_voltage: float
    ideal_hip_torque: float
    ideal_leg_force: float
    gravity: float
    def __init__(self, body_mass: _Optional[float] = ..., body_inertia: _Optional[float] = ..., hip_mass: _Optional[float] = ..., leg_mass: _Optional[float] = ..., leg_spring_stiffness: _Optional[float] = ..., leg_spring_damping: _Optional[float] = ..., hip_gear_ratio: _Optional[float] = ..., leg_screw_lead: _Optional[float] = ..., hip_motor_resistance: _Optional[float] = ..., leg_motor_resistance: _Optional[float] = ..., supply_voltage: _Optional[float] = ..., ideal_hip_torque: _Optional[float] = ..., ideal_leg_force: _Optional[float] = ..., gravity: _Optional[float] = ...) -> None: ...

class RobotInfo(_message.Message):
    __slots__ = ("robot", "name", "observation", "action", "step_dt", "control_tick", "substep", "default_config")
    ROBOT_FIELD_NUMBER: _ClassVar[int]
    NAME_FIELD_NUMBER: _ClassVar[int]
    OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    ACTION_FIELD_NUMBER: _ClassVar[int]
    STEP_DT_FIELD_NUMBER: _ClassVar[int]
    CONTROL_TICK_FIELD_NUMBER: _ClassVar[int]
    SUBSTEP_FIELD_NUMBER: _ClassVar[int]
    DEFAULT_CONFIG_FIELD_NUMBER: _ClassVar[int]
    robot: Robot
    name: str
    observation: TensorSpec
    action: TensorSpec
    step_dt: float
    control_tick: float
    substep: float
    default_config: EnvConfig
    def __init__(self, robot: _Optional[_Union[Robot, str]] = ..., name: _Optional[str] = ..., observation: _Optional[_Union[TensorSpec, _Mapping]] = ..., action: _Optional[_Union[TensorSpec, _Mapping]] = ..., step_dt: _Optional[float] = ..., control_tick: _Optional[float] = ..., substep: _Optional[float] = ..., default_config: _Optional[_Union[EnvConfig, _Mapping]] = ...) -> None: ...

class ListRobotsRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ListRobotsResponse(_message.Message):
    __slots__ = ("robots",)
    ROBOTS_FIELD_NUMBER: _ClassVar[int]
    robots: _containers.RepeatedCompositeFieldContainer[RobotInfo]
    def __init__(self, robots: _Optional[_Iterable[_Union[RobotInfo, _Mapping]]] = ...) -> None: ...

class CreateBatchRequest(_message.Message):
    __slots__ = ("robot", "num_envs", "config", "seed", "autoreset_mode")
    ROBOT_FIELD_NUMBER: _ClassVar[int]
    NUM_ENVS_FIELD_NUMBER: _ClassVar[int]
    CONFIG_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    AUTORESET_MODE_FIELD_NUMBER: _ClassVar[int]
    robot: Robot
    num_envs: int
    config: EnvConfig
    seed: int
    autoreset_mode: AutoresetMode
    def __init__(self, robot: _Optional[_Union[Robot, str]] = ..., num_envs: _Optional[int] = ..., config: _Optional[_Union[EnvConfig, _Mapping]] = ..., seed: _Optional[int] = ..., autoreset_mode: _Optional[_Union[AutoresetMode, str]] = ...) -> None: ...

class CreateBatchResponse(_message.Message):
    __slots__ = ("batch_id", "spec", "num_envs", "autoreset_mode")
    BATCH_ID_FIELD_NUMBER: _ClassVar[int]
    SPEC_FIELD_NUMBER: _ClassVar[int]
    NUM_ENVS_FIELD_NUMBER: _ClassVar[int]
    AUTORESET_MODE_FIELD_NUMBER: _ClassVar[int]
    batch_id: str
    spec: RobotInfo
    num_envs: int
    autoreset_mode: AutoresetMode
    def __init__(self, batch_id: _Optional[str] = ..., spec: _Optional[_Union[RobotInfo, _Mapping]] = ..., num_envs: _Optional[int] = ..., autoreset_mode: _Optional[_Union[AutoresetMode, str]] = ...) -> None: ...

class Command(_message.Message):
    __slots__ = ("speed", "height")
    SPEED_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    speed: float
    height: float
    def __init__(self, speed: _Optional[float] = ..., height: _Optional[float] = ...) -> None: ...

class ResetRequest(_message.Message):
    __slots__ = ("batch_id", "mask", "seed", "seeds", "commands")
    BATCH_ID_FIELD_NUMBER: _ClassVar[int]
    MASK_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    SEEDS_FIELD_NUMBER: _ClassVar[int]
    COMMANDS_FIELD_NUMBER: _ClassVar[int]
    batch_id: str
    mask: Tensor
    seed: int
    seeds: Tensor
    commands: _containers.RepeatedCompositeFieldContainer[Command]
    def __init__(self, batch_id: _Optional[str] = ..., mask: _Optional[_Union[Tensor, _Mapping]] = ..., seed: _Optional[int] = ..., seeds: _Optional[_Union[Tensor, _Mapping]] = ..., commands: _Optional[_Iterable[_Union[Command, _Mapping]]] = ...) -> None: ...

class ResetResponse(_message.Message):
    __slots__ = ("observations",)
    OBSERVATIONS_FIELD_NUMBER: _ClassVar[int]
    observations: Tensor
    def __init__(self, observations: _Optional[_Union[Tensor, _Mapping]] = ...) -> None: ...

class StepRequest(_message.Message):
    __slots__ = ("batch_id", "actions")
    BATCH_ID_FIELD_NUMBER: _ClassVar[int]
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    batch_id: str
    actions: Tensor
    def __init__(self, batch_id: _Optional[str] = ..., actions: _Optional[_Union[Tensor, _Mapping]] = ...) -> None: ...

class StepResult(_message.Message):
    __slots__ = ("observations", "rewards", "terminated", "truncated", "diverged", "autoreset", "energy_in", "energy_out", "final_observations", "final_stats", "step_index", "reward_survive", "reward_forward", "reward_ctrl", "reward_tracking", "x_position", "reward_height", "reward_attitude", "reward_fall")
    OBSERVATIONS_FIELD_NUMBER: _ClassVar[int]
    REWARDS_FIELD_NUMBER: _ClassVar[int]
    TERMINATED_FIELD_NUMBER: _ClassVar[int]
    TRUNCATED_FIELD_NUMBER: _ClassVar[int]
    DIVERGED_FIELD_NUMBER: _ClassVar[int]
    AUTORESET_FIELD_NUMBER: _ClassVar[int]
    ENERGY_IN_FIELD_NUMBER: _ClassVar[int]
    ENERGY_OUT_FIELD_NUMBER: _ClassVar[int]
    FINAL_OBSERVATIONS_FIELD_NUMBER: _ClassVar[int]
    FINAL_STATS_FIELD_NUMBER: _ClassVar[int]
    STEP_INDEX_FIELD_NUMBER: _ClassVar[int]
    REWARD_SURVIVE_FIELD_NUMBER: _ClassVar[int]
    REWARD_FORWARD_FIELD_NUMBER: _ClassVar[int]
    REWARD_CTRL_FIELD_NUMBER: _ClassVar[int]
    REWARD_TRACKING_FIELD_NUMBER: _ClassVar[int]
    X_POSITION_FIELD_NUMBER: _ClassVar[int]
    REWARD_HEIGHT_FIELD_NUMBER: _ClassVar[int]
    REWARD_ATTITUDE_FIELD_NUMBER: _ClassVar[int]
    REWARD_FALL_FIELD_NUMBER: _ClassVar[int]
    observations: Tensor
    rewards: Tensor
    terminated: Tensor
    truncated: Tensor
    diverged: Tensor
    autoreset: Tensor
    energy_in: Tensor
    energy_out: Tensor
    final_observations: Tensor
    final_stats: _containers.RepeatedCompositeFieldContainer[EnvEpisodeStats]
    step_index: int
    reward_survive: Tensor
    reward_forward: Tensor
    reward_ctrl: Tensor
    reward_tracking: Tensor
    x_position: Tensor
    reward_height: Tensor
    reward_attitude: Tensor
    reward_fall: Tensor
    def __init__(self, observations: _Optional[_Union[Tensor, _Mapping]] = ..., rewards: _Optional[_Union[Tensor, _Mapping]] = ..., terminated: _Optional[_Union[Tensor, _Mapping]] = ..., truncated: _Optional[_Union[Tensor, _Mapping]] = ..., diverged: _Optional[_Union[Tensor, _Mapping]] = ..., autoreset: _Optional[_Union[Tensor, _Mapping]] = ..., energy_in: _Optional[_Union[Tensor, _Mapping]] = ..., energy_out: _Optional[_Union[Tensor, _Mapping]] = ..., final_observations: _Optional[_Union[Tensor, _Mapping]] = ..., final_stats: _Optional[_Iterable[_Union[EnvEpisodeStats, _Mapping]]] = ..., step_index: _Optional[int] = ..., reward_survive: _Optional[_Union[Tensor, _Mapping]] = ..., reward_forward: _Optional[_Union[Tensor, _Mapping]] = ..., reward_ctrl: _Optional[_Union[Tensor, _Mapping]] = ..., reward_tracking: _Optional[_Union[Tensor, _Mapping]] = ..., x_position: _Optional[_Union[Tensor, _Mapping]] = ..., reward_height: _Optional[_Union[Tensor, _Mapping]] = ..., reward_attitude: _Optional[_Union[Tensor, _Mapping]] = ..., reward_fall: _Optional[_Union[Tensor, _Mapping]] = ...) -> None: ...

class StepResponse(_message.Message):
    __slots__ = ("result",)
    RESULT_FIELD_NUMBER: _ClassVar[int]
    result: StepResult
    def __init__(self, result: _Optional[_Union[StepResult, _Mapping]] = ...) -> None: ...

class StepStreamRequest(_message.Message):
    __slots__ = ("batch_id", "actions")
    BATCH_ID_FIELD_NUMBER: _ClassVar[int]
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    batch_id: str
    actions: Tensor
    def __init__(self, batch_id: _Optional[str] = ..., actions: _Optional[_Union[Tensor, _Mapping]] = ...) -> None: ...

class StepStreamResponse(_message.Message):
    __slots__ = ("result",)
    RESULT_FIELD_NUMBER: _ClassVar[int]
    result: StepResult
    def __init__(self, result: _Optional[_Union[StepResult, _Mapping]] = ...) -> None: ...

class BaselineStepRequest(_message.Message):
    __slots__ = ("batch_id", "mask", "actions", "residual")
    BATCH_ID_FIELD_NUMBER: _ClassVar[int]
    MASK_FIELD_NUMBER: _ClassVar[int]
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    RESIDUAL_FIELD_NUMBER: _ClassVar[int]
    batch_id: str
    mask: Tensor
    actions: Tensor
    residual: bool
    def __init__(self, batch_id: _Optional[str] = ..., mask: _Optional[_Union[Tensor, _Mapping]] = ..., actions: _Optional[_Union[Tensor, _Mapping]] = ..., residual: _Optional[bool] = ...) -> None: ...

class BaselineStepResponse(_message.Message):
    __slots__ = ("result", "actions")
    RESULT_FIELD_NUMBER: _ClassVar[int]
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    result: StepResult
    actions: Tensor
    def __init__(self, result: _Optional[_Union[StepResult, _Mapping]] = ..., actions: _Optional[_Union[Tensor, _Mapping]] = ...) -> None: ...

class MotorEnergy(_message.Message):
    __slots__ = ("motor", "input", "input_signed", "output", "efficiency", "efficiency_defined")
    MOTOR_FIELD_NUMBER: _ClassVar[int]
    INPUT_FIELD_NUMBER: _ClassVar[int]
    INPUT_SIGNED_FIELD_NUMBER: _ClassVar[int]
    OUTPUT_FIELD_NUMBER: _ClassVar[int]
    EFFICIENCY_FIELD_NUMBER: _ClassVar[int]
    EFFICIENCY_DEFINED_FIELD_NUMBER: _ClassVar[int]
    motor: str
    input: float
    input_signed: float
    output: float
    efficiency: float
    efficiency_defined: bool
    def __init__(self, motor: _Optional[str] = ..., input: _Optional[float] = ..., input_signed: _Optional[float] = ..., output: _Optional[float] = ..., efficiency: _Optional[float] = ..., efficiency_defined: _Optional[bool] = ...) -> None: ...

class EpisodeStats(_message.Message):
    __slots__ = ("episode_return", "length", "distance", "motors", "energy_in", "energy_out", "cost_of_transport", "specific_resistance", "efficiency", "ledger_closure", "ledger_residual", "per_distance_defined", "efficiency_defined", "divergence")
    EPISODE_RETURN_FIELD_NUMBER: _ClassVar[int]
    LENGTH_FIELD_NUMBER: _ClassVar[int]
    DISTANCE_FIELD_NUMBER: _ClassVar[int]
    MOTORS_FIELD_NUMBER: _ClassVar[int]
    ENERGY_IN_FIELD_NUMBER: _ClassVar[int]
    ENERGY_OUT_FIELD_NUMBER: _ClassVar[int]
    COST_OF_TRANSPORT_FIELD_NUMBER: _ClassVar[int]
    SPECIFIC_RESISTANCE_FIELD_NUMBER: _ClassVar[int]
    EFFICIENCY_FIELD_NUMBER: _ClassVar[int]
    LEDGER_CLOSURE_FIELD_NUMBER: _ClassVar[int]
    LEDGER_RESIDUAL_FIELD_NUMBER: _ClassVar[int]
    PER_DISTANCE_DEFINED_FIELD_NUMBER: _ClassVar[int]
    EFFICIENCY_DEFINED_FIELD_NUMBER: _ClassVar[int]
    DIVERGENCE_FIELD_NUMBER: _ClassVar[int]
    episode_return: float
    length: int
    distance: float
    motors: _containers.RepeatedCompositeFieldContainer[MotorEnergy]
    energy_in: float
    energy_out: float
    cost_of_transport: float
    specific_resistance: float
    efficiency: float
    ledger_closure: float
    ledger_residual: float
    per_distance_defined: bool
    efficiency_defined: bool
    divergence: Divergence
    def __init__(self, episode_return: _Optional[float] = ..., length: _Optional[int] = ..., distance: _Optional[float] = ..., motors: _Optional[_Iterable[_Union[MotorEnergy, _Mapping]]] = ..., energy_in: _Optional[float] = ..., energy_out: _Optional[float] = ..., cost_of_transport: _Optional[float] = ..., specific_resistance: _Optional[float] = ..., efficiency: _Optional[float] = ..., ledger_closure: _Optional[float] = ..., ledger_residual: _Optional[float] = ..., per_distance_defined: _Optional[bool] = ..., efficiency_defined: _Optional[bool] = ..., divergence: _Optional[_Union[Divergence, str]] = ...) -> None: ...

class EnvEpisodeStats(_message.Message):
    __slots__ = ("env_index", "current", "last_finished")
    ENV_INDEX_FIELD_NUMBER: _ClassVar[int]
    CURRENT_FIELD_NUMBER: _ClassVar[int]
    LAST_FINISHED_FIELD_NUMBER: _ClassVar[int]
    env_index: int
    current: EpisodeStats
    last_finished: EpisodeStats
    def __init__(self, env_index: _Optional[int] = ..., current: _Optional[_Union[EpisodeStats, _Mapping]] = ..., last_finished: _Optional[_Union[EpisodeStats, _Mapping]] = ...) -> None: ...

class GetEpisodeStatsRequest(_message.Message):
    __slots__ = ("batch_id", "env_indices")
    BATCH_ID_FIELD_NUMBER: _ClassVar[int]
    ENV_INDICES_FIELD_NUMBER: _ClassVar[int]
    batch_id: str
    env_indices: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, batch_id: _Optional[str] = ..., env_indices: _Optional[_Iterable[int]] = ...) -> None: ...

class GetEpisodeStatsResponse(_message.Message):
    __slots__ = ("stats", "step_index")
    STATS_FIELD_NUMBER: _ClassVar[int]
    STEP_INDEX_FIELD_NUMBER: _ClassVar[int]
    stats: _containers.RepeatedCompositeFieldContainer[EnvEpisodeStats]
    step_index: int
    def __init__(self, stats: _Optional[_Iterable[_Union[EnvEpisodeStats, _Mapping]]] = ..., step_index: _Optional[int] = ...) -> None: ...

class SnapshotRequest(_message.Message):
    __slots__ = ("batch_id", "env_index")
    BATCH_ID_FIELD_NUMBER: _ClassVar[int]
    ENV_INDEX_FIELD_NUMBER: _ClassVar[int]
    batch_id: str
    env_index: int
    def __init__(self, batch_id: _Optional[str] = ..., env_index: _Optional[int] = ...) -> None: ...

class SnapshotResponse(_message.Message):
    __slots__ = ("robot", "state")
    ROBOT_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    robot: Robot
    state: bytes
    def __init__(self, robot: _Optional[_Union[Robot, str]] = ..., state: _Optional[bytes] = ...) -> None: ...

class RestoreRequest(_message.Message):
    __slots__ = ("batch_id", "env_index", "state")
    BATCH_ID_FIELD_NUMBER: _ClassVar[int]
    ENV_INDEX_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    batch_id: str
    env_index: int
    state: bytes
    def __init__(self, batch_id: _Optional[str] = ..., env_index: _Optional[int] = ..., state: _Optional[bytes] = ...) -> None: ...

class RestoreResponse(_message.Message):
    __slots__ = ("observation",)
    OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    observation: Tensor
    def __init__(self, observation: _Optional[_Union[Tensor, _Mapping]] = ...) -> None: ...

class CloseBatchRequest(_message.Message):
    __slots__ = ("batch_id",)
    BATCH_ID_FIELD_NUMBER: _ClassVar[int]
    batch_id: str
    def __init__(self, batch_id: _Optional[str] = ...) -> None: ...

class CloseBatchResponse(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...
