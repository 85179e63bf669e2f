from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class DType(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    DTYPE_UNSPECIFIED: _ClassVar[DType]
    FLOAT64: _ClassVar[DType]
    FLOAT32: _ClassVar[DType]

class ErrorCode(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    ERROR_CODE_UNSPECIFIED: _ClassVar[ErrorCode]
    DECODE: _ClassVar[ErrorCode]
    INVALID_ARGUMENT: _ClassVar[ErrorCode]
    DIMENSION: _ClassVar[ErrorCode]
    NON_FINITE: _ClassVar[ErrorCode]
    EMPTY_BATCH: _ClassVar[ErrorCode]
    BATCH_TOO_LARGE: _ClassVar[ErrorCode]
    UNKNOWN_MODEL: _ClassVar[ErrorCode]
    NOT_FITTED: _ClassVar[ErrorCode]
    NOT_ENOUGH_DATA: _ClassVar[ErrorCode]
    ALREADY_EXISTS: _ClassVar[ErrorCode]
    NUMERICAL: _ClassVar[ErrorCode]
    STORAGE: _ClassVar[ErrorCode]
    BAD_KEY: _ClassVar[ErrorCode]
    INTERNAL: _ClassVar[ErrorCode]
    REQUEST_TOO_LARGE: _ClassVar[ErrorCode]
    REPLY_TOO_LARGE: _ClassVar[ErrorCode]
    BUSY: _ClassVar[ErrorCode]
    TOO_MANY_MODELS: _ClassVar[ErrorCode]
    LIMIT_EXCEEDED: _ClassVar[ErrorCode]

class RewardScale(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    STD_DEV: _ClassVar[RewardScale]
    VARIANCE: _ClassVar[RewardScale]
DTYPE_UNSPECIFIED: DType
FLOAT64: DType
FLOAT32: DType
ERROR_CODE_UNSPECIFIED: ErrorCode
DECODE: ErrorCode
INVALID_ARGUMENT: ErrorCode
DIMENSION: ErrorCode
NON_FINITE: ErrorCode
EMPTY_BATCH: ErrorCode
BATCH_TOO_LARGE: ErrorCode
UNKNOWN_MODEL: ErrorCode
NOT_FITTED: ErrorCode
NOT_ENOUGH_DATA: ErrorCode
ALREADY_EXISTS: ErrorCode
NUMERICAL: ErrorCode
STORAGE: ErrorCode
BAD_KEY: ErrorCode
INTERNAL: ErrorCode
REQUEST_TOO_LARGE: ErrorCode
REPLY_TOO_LARGE: ErrorCode
BUSY: ErrorCode
TOO_MANY_MODELS: ErrorCode
LIMIT_EXCEEDED: ErrorCode
STD_DEV: RewardScale
VARIANCE: RewardScale

class Array(_message.Message):
    __slots__ = ("data", "shape", "dtype")
    DATA_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    data: bytes
    shape: _containers.RepeatedScalarFieldContainer[int]
    dtype: DType
    def __init__(self, data: _Optional[bytes] = ..., shape: _Optional[_Iterable[int]] = ..., dtype: _Optional[_Union[DType, str]] = ...) -> None: ...

class Error(_message.Message):
    __slots__ = ("code", "message")
    CODE_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    code: ErrorCode
    message: str
    def __init__(self, code: _Optional[_Union[ErrorCode, str]] = ..., message: _Optional[str] = ...) -> None: ...

class MeanRule(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class SampleRule(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class HotGpRule(_message.Message):
    __slots__ = ("q_lo", "q_hi", "sample_state", "reward_scale")
    Q_LO_FIELD_NUMBER: _ClassVar[int]
    Q_HI_FIELD_NUMBER: _ClassVar[int]
    SAMPLE_STATE_FIELD_NUMBER: _ClassVar[int]
    REWARD_SCALE_FIELD_NUMBER: _ClassVar[int]
    q_lo: float
    q_hi: float
    sample_state: bool
    reward_scale: RewardScale
    def __init__(self, q_lo: _Optional[float] = ..., q_hi: _Optional[float] = ..., sample_state: _Optional[bool] = ..., reward_scale: _Optional[_Union[RewardScale, str]] = ...) -> None: ...

class OptimisticIndependentRule(_message.Message):
    __slots__ = ("q_lo", "q_hi", "reward_scale")
    Q_LO_FIELD_NUMBER: _ClassVar[int]
    Q_HI_FIELD_NUMBER: _ClassVar[int]
    REWARD_SCALE_FIELD_NUMBER: _ClassVar[int]
    q_lo: float
    q_hi: float
    reward_scale: RewardScale
    def __init__(self, q_lo: _Optional[float] = ..., q_hi: _Optional[float] = ..., reward_scale: _Optional[_Union[RewardScale, str]] = ...) -> None: ...

class HucrlRule(_message.Message):
    __slots__ = ("beta",)
    BETA_FIELD_NUMBER: _ClassVar[int]
    beta: float
    def __init__(self, beta: _Optional[float] = ...) -> None: ...

class HucrlSearchRule(_message.Message):
    __slots__ = ("beta", "num_samples", "clip")
    BETA_FIELD_NUMBER: _ClassVar[int]
    NUM_SAMPLES_FIELD_NUMBER: _ClassVar[int]
    CLIP_FIELD_NUMBER: _ClassVar[int]
    beta: float
    num_samples: int
    clip: float
    def __init__(self, beta: _Optional[float] = ..., num_samples: _Optional[int] = ..., clip: _Optional[float] = ...) -> None: ...

class Rule(_message.Message):
    __slots__ = ("mean", "sample", "hot_gp", "optimistic_independent", "hucrl", "hucrl_search")
    MEAN_FIELD_NUMBER: _ClassVar[int]
    SAMPLE_FIELD_NUMBER: _ClassVar[int]
    HOT_GP_FIELD_NUMBER: _ClassVar[int]
    OPTIMISTIC_INDEPENDENT_FIELD_NUMBER: _ClassVar[int]
    HUCRL_FIELD_NUMBER: _ClassVar[int]
    HUCRL_SEARCH_FIELD_NUMBER: _ClassVar[int]
    mean: MeanRule
    sample: SampleRule
    hot_gp: HotGpRule
    optimistic_independent: OptimisticIndependentRule
    hucrl: HucrlRule
    hucrl_search: HucrlSearchRule
    def __init__(self, mean: _Optional[_Union[MeanRule, _Mapping]] = ..., sample: _Optional[_Union[SampleRule, _Mapping]] = ..., hot_gp: _Optional[_Union[HotGpRule, _Mapping]] = ..., optimistic_independent: _Optional[_Union[OptimisticIndependentRule, _Mapping]] = ..., hucrl: _Optional[_Union[HucrlRule, _Mapping]] = ..., hucrl_search: _Optional[_Union[HucrlSearchRule, _Mapping]] = ...) -> None: ...

class CreateRequest(_message.Message):
    __slots__ = ("state_dim", "action_dim", "config_json", "default_rule")
    STATE_DIM_FIELD_NUMBER: _ClassVar[int]
    ACTION_DIM_FIELD_NUMBER: _ClassVar[int]
    CONFIG_JSON_FIELD_NUMBER: _ClassVar[int]
    DEFAULT_RULE_FIELD_NUMBER: _ClassVar[int]
    state_dim: int
    action_dim: int
    config_json: str
    default_rule: Rule
    def __init__(self, state_dim: _Optional[int] = ..., action_dim: _Optional[int] = ..., config_json: _Optional[str] = ..., default_rule: _Optional[_Union[Rule, _Mapping]] = ...) -> None: ...

class CreateResult(_message.Message):
    __slots__ = ("created", "status")
    CREATED_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    created: bool
    status: ModelStatus
    def __init__(self, created: _Optional[bool] = ..., status: _Optional[_Union[ModelStatus, _Mapping]] = ...) -> None: ...

class CreateResponse(_message.Message):
    __slots__ = ("version", "ok", "error")
    VERSION_FIELD_NUMBER: _ClassVar[int]
    OK_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    version: int
    ok: CreateResult
    error: Error
    def __init__(self, version: _Optional[int] = ..., ok: _Optional[_Union[CreateResult, _Mapping]] = ..., error: _Optional[_Union[Error, _Mapping]] = ...) -> None: ...

class TransitionsRequest(_message.Message):
    __slots__ = ("states", "actions", "next_states", "rewards")
    STATES_FIELD_NUMBER: _ClassVar[int]
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    NEXT_STATES_FIELD_NUMBER: _ClassVar[int]
    REWARDS_FIELD_NUMBER: _ClassVar[int]
    states: Array
    actions: Array
    next_states: Array
    rewards: Array
    def __init__(self, states: _Optional[_Union[Array, _Mapping]] = ..., actions: _Optional[_Union[Array, _Mapping]] = ..., next_states: _Optional[_Union[Array, _Mapping]] = ..., rewards: _Optional[_Union[Array, _Mapping]] = ...) -> None: ...

class TransitionsResult(_message.Message):
    __slots__ = ("accepted", "num_transitions", "created", "num_evicted", "num_received")
    ACCEPTED_FIELD_NUMBER: _ClassVar[int]
    NUM_TRANSITIONS_FIELD_NUMBER: _ClassVar[int]
    CREATED_FIELD_NUMBER: _ClassVar[int]
    NUM_EVICTED_FIELD_NUMBER: _ClassVar[int]
    NUM_RECEIVED_FIELD_NUMBER: _ClassVar[int]
    accepted: int
    num_transitions: int
    created: bool
    num_evicted: int
    num_received: int
    def __init__(self, accepted: _Optional[int] = ..., num_transitions: _Optional[int] = ..., created: _Optional[bool] = ..., num_evicted: _Optional[int] = ..., num_received: _Optional[int] = ...) -> None: ...

class TransitionsResponse(_message.Message):
    __slots__ = ("version", "ok", "error")
    VERSION_FIELD_NUMBER: _ClassVar[int]
    OK_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    version: int
    ok: TransitionsResult
    error: Error
    def __init__(self, version: _Optional[int] = ..., ok: _Optional[_Union[TransitionsResult, _Mapping]] = ..., error: _Optional[_Union[Error, _Mapping]] = ...) -> None: ...

class FitRequest(_message.Message):
    __slots__ = ("from_scratch",)
    FROM_SCRATCH_FIELD_NUMBER: _ClassVar[int]
    from_scratch: bool
    def __init__(self, from_scratch: _Optional[bool] = ...) -> None: ...

class FitReport(_message.Message):
    __slots__ = ("version", "num_transitions", "num_train", "num_val", "seconds_mean", "seconds_gp", "seconds", "mean_train_loss", "mean_val_mse", "mean_best_epoch", "gp_elbo", "gp_converged", "noise_std", "kernel_scale", "mean_lengthscale", "jitter", "seconds_queued", "report_json")
    VERSION_FIELD_NUMBER: _ClassVar[int]
    NUM_TRANSITIONS_FIELD_NUMBER: _ClassVar[int]
    NUM_TRAIN_FIELD_NUMBER: _ClassVar[int]
    NUM_VAL_FIELD_NUMBER: _ClassVar[int]
    SECONDS_MEAN_FIELD_NUMBER: _ClassVar[int]
    SECONDS_GP_FIELD_NUMBER: _ClassVar[int]
    SECONDS_FIELD_NUMBER: _ClassVar[int]
    MEAN_TRAIN_LOSS_FIELD_NUMBER: _ClassVar[int]
    MEAN_VAL_MSE_FIELD_NUMBER: _ClassVar[int]
    MEAN_BEST_EPOCH_FIELD_NUMBER: _ClassVar[int]
    GP_ELBO_FIELD_NUMBER: _ClassVar[int]
    GP_CONVERGED_FIELD_NUMBER: _ClassVar[int]
    NOISE_STD_FIELD_NUMBER: _ClassVar[int]
    KERNEL_SCALE_FIELD_NUMBER: _ClassVar[int]
    MEAN_LENGTHSCALE_FIELD_NUMBER: _ClassVar[int]
    JITTER_FIELD_NUMBER: _ClassVar[int]
    SECONDS_QUEUED_FIELD_NUMBER: _ClassVar[int]
    REPORT_JSON_FIELD_NUMBER: _ClassVar[int]
    version: int
    num_transitions: int
    num_train: int
    num_val: int
    seconds_mean: float
    seconds_gp: float
    seconds: float
    mean_train_loss: _containers.RepeatedScalarFieldContainer[float]
    mean_val_mse: _containers.RepeatedScalarFieldContainer[float]
    mean_best_epoch: int
    gp_elbo: _containers.RepeatedScalarFieldContainer[float]
    gp_converged: bool
    noise_std: _containers.RepeatedScalarFieldContainer[float]
    kernel_scale: _containers.RepeatedScalarFieldContainer[float]
    mean_lengthscale: _containers.RepeatedScalarFieldContainer[float]
    jitter: float
    seconds_queued: float
    report_json: str
    def __init__(self, version: _Optional[int] = ..., num_transitions: _Optional[int] = ..., num_train: _Optional[int] = ..., num_val: _Optional[int] = ..., seconds_mean: _Optional[float] = ..., seconds_gp: _Optional[float] = ..., seconds: _Optional[float] = ..., mean_train_loss: _Optional[_Iterable[float]] = ..., mean_val_mse: _Optional[_Iterable[float]] = ..., mean_best_epoch: _Optional[int] = ..., gp_elbo: _Optional[_Iterable[float]] = ..., gp_converged: _Optional[bool] = ..., noise_std: _Optional[_Iterable[float]] = ..., kernel_scale: _Optional[_Iterable[float]] = ..., mean_lengthscale: _Optional[_Iterable[float]] = ..., jitter: _Optional[float] = ..., seconds_queued: _Optional[float] = ..., report_json: _Optional[str] = ...) -> None: ...

class FitResponse(_message.Message):
    __slots__ = ("version", "ok", "error")
    VERSION_FIELD_NUMBER: _ClassVar[int]
    OK_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    version: int
    ok: FitReport
    error: Error
    def __init__(self, version: _Optional[int] = ..., ok: _Optional[_Union[FitReport, _Mapping]] = ..., error: _Optional[_Union[Error, _Mapping]] = ...) -> None: ...

class RolloutRequest(_message.Message):
    __slots__ = ("states", "actions", "rule", "seed", "return_prediction", "eta")
    STATES_FIELD_NUMBER: _ClassVar[int]
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    RULE_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    RETURN_PREDICTION_FIELD_NUMBER: _ClassVar[int]
    ETA_FIELD_NUMBER: _ClassVar[int]
    states: Array
    actions: Array
    rule: Rule
    seed: int
    return_prediction: bool
    eta: Array
    def __init__(self, states: _Optional[_Union[Array, _Mapping]] = ..., actions: _Optional[_Union[Array, _Mapping]] = ..., rule: _Optional[_Union[Rule, _Mapping]] = ..., seed: _Optional[int] = ..., return_prediction: _Optional[bool] = ..., eta: _Optional[_Union[Array, _Mapping]] = ...) -> None: ...

class RolloutResult(_message.Message):
    __slots__ = ("next_states", "rewards", "mean", "cov")
    NEXT_STATES_FIELD_NUMBER: _ClassVar[int]
    REWARDS_FIELD_NUMBER: _ClassVar[int]
    MEAN_FIELD_NUMBER: _ClassVar[int]
    COV_FIELD_NUMBER: _ClassVar[int]
    next_states: Array
    rewards: Array
    mean: Array
    cov: Array
    def __init__(self, next_states: _Optional[_Union[Array, _Mapping]] = ..., rewards: _Optional[_Union[Array, _Mapping]] = ..., mean: _Optional[_Union[Array, _Mapping]] = ..., cov: _Optional[_Union[Array, _Mapping]] = ...) -> None: ...

class RolloutResponse(_message.Message):
    __slots__ = ("version", "ok", "error")
    VERSION_FIELD_NUMBER: _ClassVar[int]
    OK_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    version: int
    ok: RolloutResult
    error: Error
    def __init__(self, version: _Optional[int] = ..., ok: _Optional[_Union[RolloutResult, _Mapping]] = ..., error: _Optional[_Union[Error, _Mapping]] = ...) -> None: ...

class StatusRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ModelStatus(_message.Message):
    __slots__ = ("model", "state_dim", "action_dim", "num_transitions", "version", "fitting", "last_fit", "config_json", "default_rule", "num_evicted", "num_received", "server_build", "recovery", "acknowledged_version")
    MODEL_FIELD_NUMBER: _ClassVar[int]
    STATE_DIM_FIELD_NUMBER: _ClassVar[int]
    ACTION_DIM_FIELD_NUMBER: _ClassVar[int]
    NUM_TRANSITIONS_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    FITTING_FIELD_NUMBER: _ClassVar[int]
    LAST_FIT_FIELD_NUMBER: _ClassVar[int]
    CONFIG_JSON_FIELD_NUMBER: _ClassVar[int]
    DEFAULT_RULE_FIELD_NUMBER: _ClassVar[int]
    NUM_EVICTED_FIELD_NUMBER: _ClassVar[int]
    NUM_RECEIVED_FIELD_NUMBER: _ClassVar[int]
    SERVER_BUILD_FIELD_NUMBER: _ClassVar[int]
    RECOVERY_FIELD_NUMBER: _ClassVar[int]
    ACKNOWLEDGED_VERSION_FIELD_NUMBER: _ClassVar[int]
    model: str
    state_dim: int
    action_dim: int
    num_transitions: int
    version: int
    fitting: bool
    last_fit: FitReport
    config_json: str
    default_rule: Rule
    num_evicted: int
    num_received: int
    server_build: str
    recovery: str
    acknowledged_version: int
    def __init__(self, model: _Optional[str] = ..., state_dim: _Optional[int] = ..., action_dim: _Optional[int] = ..., num_transitions: _Optional[int] = ..., version: _Optional[int] = ..., fitting: _Optional[bool] = ..., last_fit: _Optional[_Union[FitReport, _Mapping]] = ..., config_json: _Optional[str] = ..., default_rule: _Optional[_Union[Rule, _Mapping]] = ..., num_evicted: _Optional[int] = ..., num_received: _Optional[int] = ..., server_build: _Optional[str] = ..., recovery: _Optional[str] = ..., acknowledged_version: _Optional[int] = ...) -> None: ...

class StatusResponse(_message.Message):
    __slots__ = ("version", "ok", "error")
    VERSION_FIELD_NUMBER: _ClassVar[int]
    OK_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    version: int
    ok: ModelStatus
    error: Error
    def __init__(self, version: _Optional[int] = ..., ok: _Optional[_Union[ModelStatus, _Mapping]] = ..., error: _Optional[_Union[Error, _Mapping]] = ...) -> None: ...

class DeleteRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class DeleteResult(_message.Message):
    __slots__ = ("num_transitions",)
    NUM_TRANSITIONS_FIELD_NUMBER: _ClassVar[int]
    num_transitions: int
    def __init__(self, num_transitions: _Optional[int] = ...) -> None: ...

class DeleteResponse(_message.Message):
    __slots__ = ("version", "ok", "error")
    VERSION_FIELD_NUMBER: _ClassVar[int]
    OK_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    version: int
    ok: DeleteResult
    error: Error
    def __init__(self, version: _Optional[int] = ..., ok: _Optional[_Union[DeleteResult, _Mapping]] = ..., error: _Optional[_Union[Error, _Mapping]] = ...) -> None: ...

class ListRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ModelInfo(_message.Message):
    __slots__ = ("model", "state_dim", "action_dim", "num_transitions", "version", "created_unix", "last_used_unix", "bytes", "loaded", "num_evicted", "num_received", "recovery")
    MODEL_FIELD_NUMBER: _ClassVar[int]
    STATE_DIM_FIELD_NUMBER: _ClassVar[int]
    ACTION_DIM_FIELD_NUMBER: _ClassVar[int]
    NUM_TRANSITIONS_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    CREATED_UNIX_FIELD_NUMBER: _ClassVar[int]
    LAST_USED_UNIX_FIELD_NUMBER: _ClassVar[int]
    BYTES_FIELD_NUMBER: _ClassVar[int]
    LOADED_FIELD_NUMBER: _ClassVar[int]
    NUM_EVICTED_FIELD_NUMBER: _ClassVar[int]
    NUM_RECEIVED_FIELD_NUMBER: _ClassVar[int]
    RECOVERY_FIELD_NUMBER: _ClassVar[int]
    model: str
    state_dim: int
    action_dim: int
    num_transitions: int
    version: int
    created_unix: float
    last_used_unix: float
    bytes: int
    loaded: bool
    num_evicted: int
    num_received: int
    recovery: str
    def __init__(self, model: _Optional[str] = ..., state_dim: _Optional[int] = ..., action_dim: _Optional[int] = ..., num_transitions: _Optional[int] = ..., version: _Optional[int] = ..., created_unix: _Optional[float] = ..., last_used_unix: _Optional[float] = ..., bytes: _Optional[int] = ..., loaded: _Optional[bool] = ..., num_evicted: _Optional[int] = ..., num_received: _Optional[int] = ..., recovery: _Optional[str] = ...) -> None: ...

class ModelList(_message.Message):
    __slots__ = ("models",)
    MODELS_FIELD_NUMBER: _ClassVar[int]
    models: _containers.RepeatedCompositeFieldContainer[ModelInfo]
    def __init__(self, models: _Optional[_Iterable[_Union[ModelInfo, _Mapping]]] = ...) -> None: ...

class ListResponse(_message.Message):
    __slots__ = ("version", "ok", "error")
    VERSION_FIELD_NUMBER: _ClassVar[int]
    OK_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    version: int
    ok: ModelList
    error: Error
    def __init__(self, version: _Optional[int] = ..., ok: _Optional[_Union[ModelList, _Mapping]] = ..., error: _Optional[_Union[Error, _Mapping]] = ...) -> None: ...
