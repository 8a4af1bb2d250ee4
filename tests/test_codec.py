"""Round trips and strict rejection of protocol.codec / protocol.messages."""

from __future__ import annotations

import dataclasses
import json
import math

import msgpack
import numpy as np
import pytest

from protocol import codec
from protocol import messages as m
from protocol import operator as op
from protocol.codec import OLDEST_PROTOCOL, PROTOCOL_VERSION, ProtocolError, decode, encode
from protocol.records import FileFormat, frame, read_records

N_ROWS = 5
OBS_DIM = 8


def make_chunk(n: int = N_ROWS, seq: int = 3, seed: int = 0) -> m.TransitionChunk:
    """A valid chunk; array fields not named here (the schema grows) get generic valid values."""
    rng = np.random.default_rng(seed)
    known = dict(
        obs=rng.normal(size=(n, OBS_DIM)).astype(np.float32),
        action=rng.integers(0, 4, n).astype(np.int64),
        reward=rng.normal(size=n).astype(np.float32),
        next_obs=rng.normal(size=(n, OBS_DIM)).astype(np.float32),
        terminated=rng.random(n) < 0.3,
        truncated=rng.random(n) < 0.3,
        b=rng.random(n).astype(np.float32),
        source=rng.integers(0, len(m.SOURCES), n).astype(np.int8),
        agent_action=rng.integers(0, 4, n).astype(np.int64),
        policy_version=np.arange(n, dtype=np.int64) + 10,
        episode=np.full(n, 7, np.int64),
    )
    fields = {"actor_id": 2, "seq": seq}
    for name, spec in m.TransitionChunk.SCHEMA.items():
        if name in fields:
            continue
        if name in known:
            fields[name] = known[name]
            continue
        assert isinstance(spec, codec.Array) and spec.ndim == 1, f"test helper does not know field {name}"
        kind = np.dtype(spec.dtype).kind
        if kind == "f":   # e.g. discount: keep it in [0, 1]
            fields[name] = rng.uniform(0.5, 1.0, n).astype(spec.dtype)
        elif kind == "b":
            fields[name] = rng.random(n) < 0.5
        else:
            fields[name] = rng.integers(0, 3, n).astype(spec.dtype)
    return m.TransitionChunk(**fields)


ROW_FIELDS = [name for name, spec in m.TransitionChunk.SCHEMA.items()
              if isinstance(spec, codec.Array) and spec.ndim == 1]


def make_weights() -> m.PolicyWeights:
    rng = np.random.default_rng(1)
    params = [
        rng.normal(size=(OBS_DIM, 6)).astype(np.float32), rng.normal(size=6).astype(np.float32),
        rng.normal(size=(6, 3)).astype(np.float32), rng.normal(size=3).astype(np.float32),
        rng.normal(size=(3, 4)).astype(np.float32), rng.normal(size=4).astype(np.float32),
    ]
    return m.PolicyWeights(version=12, env_steps=3456, updates=789, dropout=0.1, params=params, final=False)


SAMPLES = {
    "TransitionChunk": make_chunk,
    "EpisodeSummary": lambda: m.EpisodeSummary(actor_id=1, seq=3, episode=4, ret=-123.25, length=250, expert_steps=17,
                                               handovers=4, watched=180, gaps=np.array([3, 40, 1], np.int32),
                                               person_gaps=np.zeros(0, np.int32),
                                               outcome="failure", env_steps=9000, policy_version=33),
    "ActorStatus": lambda: m.ActorStatus(actor_id=3, env_steps=100, episodes=2, chunks_sent=5, transitions_sent=320,
                                         resent_chunks=1, expert_steps=9, handovers=3, watched=40, expert_timeouts=2,
                                         weight_versions=4, aborted=1, done=True),
    "PolicyWeights": make_weights,
    "InterventionRequest": lambda: m.InterventionRequest(
        actor_id=0, episode=2, step=41, obs=np.linspace(-1, 1, OBS_DIM, dtype=np.float32), agent_action=3,
        b=0.75, lam=m.LAMBDA_NEVER, held=True, n_actions=4, kind="watch"),
    "InterventionReply": lambda: m.InterventionReply(action=2, intervene=True, expert_id="expert-0", source="human",
                                                     hold=True, pace_hz=50.0, wait=False),
    "ActorView": lambda: op.ActorView(actor_id=2, episode=3, step=17, obs=np.linspace(-1, 1, OBS_DIM, dtype=np.float32),
                                      b=0.5, lam=0.25, source="human", action=2, reward=-1.5, ret=-20.25, n_actions=4,
                                      frame=b"\xff\xd8jpeg", scene={"helipad_x1": 8.0, "helipad_x2": 12.0}),
    "OperatorState": lambda: op.OperatorState(operator_id="0", watch=2, claim=-1, present=True),
    "Credits": lambda: m.Credits(actor_id=5, allowed_steps=12345, acked_seq=17, acked_episodes=2,
                                 final_status=True),
    "Control": lambda: m.Control(command="stop", reason="budget reached"),
    "EvalResult": lambda: m.EvalResult(weight_version=8, env_steps=50000,
                                       returns=np.array([210.5, -30.0, 250.25], np.float32),
                                       outcomes={"success": 2.0, "failure": 1.0, "timeout": 0.0}, final=True),
    "EvalAck": lambda: m.EvalAck(weight_version=8, episodes=3, final=True, duplicate=False, kept=False),
    "Metrics": lambda: m.Metrics(role="learner", id="learner-0", values={"loss": 0.5, "q_mean": -3.25, "n": 7.0}),
}


def assert_same(a, b) -> None:
    if isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray)
        assert b.dtype == a.dtype
        assert b.shape == a.shape
        np.testing.assert_array_equal(b, a)
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b)
        for x, y in zip(a, b):
            assert_same(x, y)
    else:
        assert type(b) is type(a)
        assert b == a


def raw_of(msg) -> dict:
    """The wire envelope of a valid message as a plain dict, to be corrupted and re-packed by hand."""
    return msgpack.unpackb(encode(msg), raw=False)


def pack(envelope) -> bytes:
    return msgpack.packb(envelope, use_bin_type=True)


def array_record(array: np.ndarray) -> dict:
    return {"dtype": array.dtype.str, "shape": list(array.shape), "data": array.tobytes()}


# ---------------------------------------------------------------- round trips


def test_every_registered_message_has_a_sample():
    assert {cls.__name__ for cls in codec.REGISTRY.values()} == set(SAMPLES)


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_round_trip(name):
    msg = SAMPLES[name]()
    data = encode(msg)
    assert isinstance(data, bytes)
    for expected in (type(msg), None):
        out = decode(data, expected)
        assert type(out) is type(msg)
        for field in dataclasses.fields(msg):
            assert_same(getattr(msg, field.name), getattr(out, field.name))


def test_wire_envelope_form():
    raw = raw_of(SAMPLES["Credits"]())
    assert raw == {"v": PROTOCOL_VERSION, "t": "credits", "f": {"actor_id": 5, "allowed_steps": 12345, "acked_seq": 17,
                                                                 "acked_episodes": 2, "final_status": True}}
    raw = raw_of(make_chunk())
    assert raw["f"]["obs"]["dtype"] == "<f4"
    assert raw["f"]["obs"]["shape"] == [N_ROWS, OBS_DIM]
    assert len(raw["f"]["obs"]["data"]) == N_ROWS * OBS_DIM * 4


def test_malformed_shapes_and_keys_are_protocol_errors():
    zero_then_huge = pack({"v": PROTOCOL_VERSION, "t": "eval", "f": {
        "weight_version": 0, "env_steps": 0, "outcomes": {}, "final": False,
        "returns": {"dtype": "<f4", "shape": [2**63], "data": b""}}})
    with pytest.raises(ProtocolError):
        decode(zero_then_huge)
    mixed_keys = msgpack.packb({"v": PROTOCOL_VERSION, "t": "credits", "f": {"actor_id": 1, b"x": 2}}, use_bin_type=True)
    with pytest.raises(ProtocolError, match="fields"):
        decode(mixed_keys)


def test_hand_built_valid_message_decodes():
    fields = {"action": 1, "intervene": False, "expert_id": "e", "source": "heuristic", "hold": False,
              "pace_hz": 0.0, "wait": True}
    out = decode(pack({"v": PROTOCOL_VERSION, "t": "intervention_reply", "f": fields}), m.InterventionReply)
    assert (out.action, out.expert_id, out.source, out.wait) == (1, "e", "heuristic", True)


def test_operator_fields_are_checked():
    raw = raw_of(SAMPLES["InterventionReply"]())
    raw["f"]["source"] = "nobody"
    with pytest.raises(ProtocolError, match="'source'"):
        decode(pack(raw))
    with pytest.raises(ProtocolError, match="pace_hz"):
        encode(dataclasses.replace(SAMPLES["InterventionReply"](), pace_hz=-1.0))
    with pytest.raises(ProtocolError, match="'lam'.*non-finite"):
        encode(dataclasses.replace(SAMPLES["InterventionRequest"](), lam=math.inf))
    assert m.wire_lambda(math.inf) == m.LAMBDA_NEVER and m.wire_lambda(0.5) == 0.5
    with pytest.raises(ProtocolError, match="not a JPEG"):
        encode(dataclasses.replace(SAMPLES["ActorView"](), frame=b"\x89PNG"))
    with pytest.raises(ProtocolError, match="'frame'.*exceed"):
        encode(dataclasses.replace(SAMPLES["ActorView"](), frame=b"\xff\xd8" + bytes(op.MAX_FRAME_BYTES)))
    raw = raw_of(SAMPLES["ActorView"]())
    raw["f"]["frame"] = "text"
    with pytest.raises(ProtocolError, match="'frame'.*expected bytes"):
        decode(pack(raw))
    raw = raw_of(SAMPLES["OperatorState"]())
    raw["f"]["claim"] = -2
    with pytest.raises(ProtocolError, match="'claim'"):
        decode(pack(raw))


@pytest.mark.parametrize("expert_steps, handovers", [(17, 0), (17, 18), (0, 1)])
def test_an_episode_summary_with_impossible_handovers_is_refused(expert_steps, handovers):
    with pytest.raises(ProtocolError, match="handovers"):
        encode(dataclasses.replace(SAMPLES["EpisodeSummary"](), expert_steps=expert_steps, handovers=handovers))
    raw = raw_of(SAMPLES["EpisodeSummary"]())
    raw["f"].update(expert_steps=expert_steps, handovers=handovers)
    with pytest.raises(ProtocolError, match="handovers"):
        decode(pack(raw))


@pytest.mark.parametrize("expert_steps, watched", [(17, 16), (17, 251), (0, 251)])
def test_an_episode_summary_with_impossible_watched_steps_is_refused(expert_steps, watched):
    """Every expert step was one the expert was shown: fewer watched than flown, or more than the episode
    had, is no summary an actor sends."""
    handovers = 1 if expert_steps else 0
    with pytest.raises(ProtocolError, match="watched"):
        encode(dataclasses.replace(SAMPLES["EpisodeSummary"](), expert_steps=expert_steps, handovers=handovers,
                                   watched=watched))
    raw = raw_of(SAMPLES["EpisodeSummary"]())
    raw["f"].update(expert_steps=expert_steps, handovers=handovers, watched=watched)
    with pytest.raises(ProtocolError, match="watched"):
        decode(pack(raw))


@pytest.mark.parametrize("gaps, problem", [([3, 40], "2 gaps for 4 handovers"), ([3, 0, 1], "at least 1"),
                                           ([3, 200, 31], "at most the agent's steps")])
def test_an_episode_summary_with_impossible_gaps_between_handovers_is_refused(gaps, problem):
    """One gap per handover after the first, each at least one agent step, together no more than the
    episode's 233 agent steps."""
    with pytest.raises(ProtocolError, match=problem):
        encode(dataclasses.replace(SAMPLES["EpisodeSummary"](), gaps=np.array(gaps, np.int32)))
    raw = raw_of(SAMPLES["EpisodeSummary"]())
    raw["f"]["gaps"] = m.EpisodeSummary.SCHEMA["gaps"].pack(gaps)
    with pytest.raises(ProtocolError, match=problem):
        decode(pack(raw))
    raw["f"]["gaps"] = {"dtype": "<i8", "shape": [3], "data": np.array([3, 40, 1], np.int64).tobytes()}
    with pytest.raises(ProtocolError, match="'gaps': dtype"):
        decode(pack(raw))


@pytest.mark.parametrize("person_gaps", [[0], [100, 148]])
def test_an_episode_summary_with_impossible_gaps_between_a_persons_handovers_is_refused(person_gaps):
    """Each gap at least a step, and the gaps with a step of each of the handovers they separate fit in
    the episode's 250 steps (100 + 147 would)."""
    raw = raw_of(SAMPLES["EpisodeSummary"]())
    raw["f"]["person_gaps"] = m.EpisodeSummary.SCHEMA["person_gaps"].pack(person_gaps)
    with pytest.raises(ProtocolError, match="a person's handovers"):
        decode(pack(raw))
    raw["f"]["person_gaps"] = m.EpisodeSummary.SCHEMA["person_gaps"].pack([100, 147])
    assert decode(pack(raw)).person_gaps.tolist() == [100, 147]


@pytest.mark.parametrize("expert_steps, watched", [(9, 8), (9, 101)])
def test_an_actor_status_with_impossible_watched_steps_is_refused(expert_steps, watched):
    raw = raw_of(SAMPLES["ActorStatus"]())
    raw["f"].update(expert_steps=expert_steps, watched=watched)
    with pytest.raises(ProtocolError, match="watched"):
        decode(pack(raw))
    raw["f"].update(watched=expert_steps)
    assert decode(pack(raw)).watched == expert_steps


def test_chunk_len_and_single_row_round_trip():
    chunk = make_chunk(n=1)
    assert len(chunk) == 1
    assert len(decode(encode(chunk), m.TransitionChunk)) == 1


# ---------------------------------------------------------------- envelope-level rejection


@pytest.mark.parametrize("version", [0, 1, PROTOCOL_VERSION + 1, "2", None])
def test_wrong_protocol_version(version):
    raw = raw_of(SAMPLES["Credits"]())
    raw["v"] = version
    with pytest.raises(ProtocolError, match="protocol version"):
        decode(pack(raw))


def test_a_message_of_an_older_protocol_decodes_unless_its_own_schema_changed_since():
    raw = raw_of(SAMPLES["Credits"]())
    raw["v"] = OLDEST_PROTOCOL
    assert decode(pack(raw)) == SAMPLES["Credits"]()
    ack = raw_of(SAMPLES["EvalAck"]())
    ack["v"] = m.EvalAck.SINCE - 1
    with pytest.raises(ProtocolError, match="eval_ack of protocol version 5: its schema changed in version 6"):
        decode(pack(ack))


def test_a_record_file_of_an_older_protocol_is_read_and_its_messages_decoded(tmp_path):
    chunk = SAMPLES["TransitionChunk"]()
    raw = raw_of(chunk)
    raw["v"] = OLDEST_PROTOCOL
    path = tmp_path / "older"
    path.write_bytes(frame(0, json.dumps({"format": "older data", "version": 1, "protocol": OLDEST_PROTOCOL}).encode())
                     + frame(1, pack(raw)))
    contents = read_records(path, FileFormat("older data", 1))
    assert encode(decode(contents.records[0].payload, m.TransitionChunk)) == encode(chunk)


@pytest.mark.parametrize("t", ["bogus", "", 7, None])
def test_unknown_type(t):
    raw = raw_of(SAMPLES["Credits"]())
    raw["t"] = t
    with pytest.raises(ProtocolError, match="unknown message type"):
        decode(pack(raw))


def test_type_other_than_expected():
    data = encode(SAMPLES["Credits"]())
    with pytest.raises(ProtocolError, match="expected 'transitions'"):
        decode(data, m.TransitionChunk)
    # and it does decode when nothing or the right class is expected
    assert isinstance(decode(data, m.Credits), m.Credits)


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_missing_field(name):
    raw = raw_of(SAMPLES[name]())
    victim = sorted(raw["f"])[0]
    del raw["f"][victim]
    with pytest.raises(ProtocolError, match="fields"):
        decode(pack(raw))


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_extra_field(name):
    raw = raw_of(SAMPLES[name]())
    raw["f"]["sneaky"] = 1
    with pytest.raises(ProtocolError, match="fields"):
        decode(pack(raw))


@pytest.mark.parametrize("envelope", [
    [1, "credits", {}],
    {"v": PROTOCOL_VERSION, "t": "credits"},
    {"v": PROTOCOL_VERSION, "t": "credits",
     "f": {"actor_id": 5, "allowed_steps": 1, "acked_seq": 0, "acked_episodes": 0, "final_status": False}, "x": 0},
    {"v": PROTOCOL_VERSION, "t": "credits", "f": [5, 1, 0]},
    "credits",
])
def test_not_an_envelope(envelope):
    with pytest.raises(ProtocolError):
        decode(pack(envelope))


@pytest.mark.parametrize("garbage", [
    b"",
    b"\xc1",                      # a byte msgpack never uses
    b"\x93\x01",                  # array of 3 announced, 1 given (truncated)
    b"hello, this is not msgpack \xff\xfe",
    bytes(range(256)),
])
def test_not_msgpack_garbage(garbage):
    with pytest.raises(ProtocolError):
        decode(garbage)


def test_trailing_bytes_after_valid_message():
    with pytest.raises(ProtocolError, match="msgpack"):
        decode(encode(SAMPLES["Credits"]()) + b"\x00")


def test_oversized_payload(monkeypatch):
    data = encode(make_chunk())
    monkeypatch.setattr(codec, "MAX_MESSAGE_BYTES", len(data))
    assert isinstance(decode(data, m.TransitionChunk), m.TransitionChunk)  # exactly at the limit is fine
    monkeypatch.setattr(codec, "MAX_MESSAGE_BYTES", len(data) - 1)
    with pytest.raises(ProtocolError, match="exceeds"):
        decode(data, m.TransitionChunk)


def test_too_many_array_elements_claimed():
    raw = raw_of(make_chunk())
    raw["f"]["obs"]["shape"] = [codec.MAX_ARRAY_ELEMENTS, 2]
    with pytest.raises(ProtocolError, match="obs"):
        decode(pack(raw))


# ---------------------------------------------------------------- field-level rejection


def test_wrong_dtype_float64_obs():
    raw = raw_of(make_chunk())
    raw["f"]["obs"] = array_record(make_chunk().obs.astype(np.float64))
    with pytest.raises(ProtocolError, match="'obs'.*dtype"):
        decode(pack(raw))


@pytest.mark.parametrize("field,bad", [
    ("action", np.zeros(N_ROWS, np.int32)),
    ("terminated", np.zeros(N_ROWS, np.uint8)),
    ("reward", np.zeros(N_ROWS, np.float16)),
    ("b", np.zeros(N_ROWS, ">f4")),           # right kind, wrong byte order
    ("source", np.zeros(N_ROWS, np.int64)),   # an index, but not the schema's int8
])
def test_wrong_dtype_other_fields(field, bad):
    raw = raw_of(make_chunk())
    raw["f"][field] = array_record(bad)
    with pytest.raises(ProtocolError, match=f"'{field}'.*dtype"):
        decode(pack(raw))


def test_wrong_rank():
    raw = raw_of(make_chunk())
    obs = make_chunk().obs
    raw["f"]["obs"] = array_record(obs.reshape(-1))            # rank 1 instead of 2
    with pytest.raises(ProtocolError, match="'obs'.*rank-2"):
        decode(pack(raw))
    raw = raw_of(make_chunk())
    raw["f"]["reward"] = array_record(np.zeros((N_ROWS, 1), np.float32))  # rank 2 instead of 1
    with pytest.raises(ProtocolError, match="'reward'.*rank-1"):
        decode(pack(raw))


@pytest.mark.parametrize("shape", [[N_ROWS, -1], [N_ROWS, 8.0], [N_ROWS, True], "5x8", None])
def test_malformed_shape(shape):
    raw = raw_of(make_chunk())
    raw["f"]["obs"]["shape"] = shape
    with pytest.raises(ProtocolError, match="'obs'"):
        decode(pack(raw))


@pytest.mark.parametrize("delta", [-4, -1, 1, 4])
def test_data_length_not_matching_shape(delta):
    raw = raw_of(make_chunk())
    data = raw["f"]["obs"]["data"]
    raw["f"]["obs"]["data"] = data[:delta] if delta < 0 else data + b"\x00" * delta
    with pytest.raises(ProtocolError, match="'obs'.*data size"):
        decode(pack(raw))


def test_array_record_malformed():
    raw = raw_of(make_chunk())
    raw["f"]["reward"] = list(range(N_ROWS))
    with pytest.raises(ProtocolError, match="'reward'"):
        decode(pack(raw))
    raw = raw_of(make_chunk())
    raw["f"]["reward"]["extra"] = 1
    with pytest.raises(ProtocolError, match="'reward'"):
        decode(pack(raw))
    raw = raw_of(make_chunk())
    raw["f"]["reward"]["data"] = "not bytes"
    with pytest.raises(ProtocolError, match="'reward'"):
        decode(pack(raw))


@pytest.mark.parametrize("field,value", [("reward", np.nan), ("obs", np.inf), ("next_obs", -np.inf), ("b", np.nan)])
def test_non_finite_in_float_array(field, value):
    raw = raw_of(make_chunk())
    arr = getattr(make_chunk(), field).copy()
    arr.reshape(-1)[1] = value
    raw["f"][field] = array_record(arr)
    with pytest.raises(ProtocolError, match=f"'{field}'.*non-finite"):
        decode(pack(raw))


def test_non_finite_in_float_array_also_refused_by_encode():
    chunk = make_chunk()
    chunk.reward[0] = np.nan
    with pytest.raises(ProtocolError, match="non-finite"):
        encode(chunk)


@pytest.mark.parametrize("name,field,value", [
    ("EpisodeSummary", "ret", math.nan),
    ("EpisodeSummary", "ret", math.inf),
    ("InterventionRequest", "b", -math.inf),
    ("PolicyWeights", "dropout", math.nan),
])
def test_non_finite_float_scalar(name, field, value):
    raw = raw_of(SAMPLES[name]())
    raw["f"][field] = value
    with pytest.raises(ProtocolError, match=f"'{field}'.*non-finite"):
        decode(pack(raw))


def test_non_finite_scalar_refused_by_encode():
    with pytest.raises(ProtocolError, match="non-finite"):
        encode(dataclasses.replace(SAMPLES["EpisodeSummary"](), ret=math.nan))


def test_non_finite_in_float_map():
    raw = raw_of(SAMPLES["Metrics"]())
    raw["f"]["values"]["loss"] = math.nan
    with pytest.raises(ProtocolError, match="non-finite"):
        decode(pack(raw))


@pytest.mark.parametrize("name,field", [
    ("EpisodeSummary", "episode"),
    ("Credits", "acked_seq"),
    ("TransitionChunk", "seq"),
    ("InterventionReply", "action"),
])
def test_bool_where_int_expected(name, field):
    raw = raw_of(SAMPLES[name]())
    raw["f"][field] = True
    with pytest.raises(ProtocolError, match=f"'{field}'.*expected int"):
        decode(pack(raw))


@pytest.mark.parametrize("value", [1.0, "3", None])
def test_other_non_int_where_int_expected(value):
    raw = raw_of(SAMPLES["Credits"]())
    raw["f"]["allowed_steps"] = value
    with pytest.raises(ProtocolError, match="'allowed_steps'.*expected int"):
        decode(pack(raw))


def test_int_where_bool_expected():
    raw = raw_of(SAMPLES["ActorStatus"]())
    raw["f"]["done"] = 1
    with pytest.raises(ProtocolError, match="'done'.*expected bool"):
        decode(pack(raw))


def test_bool_where_float_expected():
    raw = raw_of(SAMPLES["EpisodeSummary"]())
    raw["f"]["ret"] = True
    with pytest.raises(ProtocolError, match="'ret'.*expected float"):
        decode(pack(raw))


def test_int_range_limits():
    raw = raw_of(SAMPLES["Credits"]())
    raw["f"]["acked_seq"] = -1
    with pytest.raises(ProtocolError, match="'acked_seq'.*outside"):
        decode(pack(raw))
    raw = raw_of(SAMPLES["InterventionRequest"]())
    raw["f"]["n_actions"] = 0
    with pytest.raises(ProtocolError, match="'n_actions'"):
        decode(pack(raw))


def test_string_choices_and_length():
    raw = raw_of(SAMPLES["Control"]())
    raw["f"]["command"] = "start"
    with pytest.raises(ProtocolError, match="'command'"):
        decode(pack(raw))
    raw = raw_of(SAMPLES["EpisodeSummary"]())
    raw["f"]["outcome"] = "draw"
    with pytest.raises(ProtocolError, match="'outcome'"):
        decode(pack(raw))
    raw = raw_of(SAMPLES["InterventionReply"]())
    raw["f"]["expert_id"] = "x" * 65
    with pytest.raises(ProtocolError, match="'expert_id'.*longer"):
        decode(pack(raw))


# ---------------------------------------------------------------- cross-field validation


@pytest.mark.parametrize("field", [f for f in ROW_FIELDS if f != "action"])
def test_inconsistent_chunk_row_counts(field):
    chunk = make_chunk()
    raw = raw_of(chunk)
    raw["f"][field] = array_record(getattr(chunk, field)[:-1])
    with pytest.raises(ProtocolError, match=f"transitions: field '{field}'"):
        decode(pack(raw))


def test_inconsistent_chunk_obs_rows():
    chunk = make_chunk()
    raw = raw_of(chunk)
    raw["f"]["obs"] = array_record(chunk.obs[:-1])
    with pytest.raises(ProtocolError, match=f"transitions: field 'obs' has {N_ROWS - 1} rows, expected {N_ROWS}"):
        decode(pack(raw))
    raw = raw_of(chunk)
    raw["f"]["next_obs"] = array_record(chunk.next_obs[:, :-1])
    mismatch = rf"transitions: obs \({N_ROWS}, {OBS_DIM}\) / next_obs \({N_ROWS}, {OBS_DIM - 1}\) do not match"
    with pytest.raises(ProtocolError, match=mismatch):
        decode(pack(raw))
    raw = raw_of(chunk)                      # obs and next_obs agree with each other, not with the rows
    raw["f"]["obs"] = array_record(chunk.obs[:-1])
    raw["f"]["next_obs"] = array_record(chunk.next_obs[:-1])
    with pytest.raises(ProtocolError, match=f"transitions: field 'obs' has {N_ROWS - 1} rows"):
        decode(pack(raw))


def test_chunk_empty_negative_b_negative_action():
    empty = make_chunk(n=1)
    raw = raw_of(empty)
    for name, spec in m.TransitionChunk.SCHEMA.items():
        if isinstance(spec, codec.Array):
            arr = getattr(empty, name)[:0]
            raw["f"][name] = array_record(arr)
    with pytest.raises(ProtocolError, match="chunk of 0 rows"):
        decode(pack(raw))
    for field, value, message in [("b", -0.5, "negative uncertainty b"), ("action", -1, "negative action index"),
                                  ("agent_action", -2, "negative action index")]:
        chunk = make_chunk()
        getattr(chunk, field)[0] = value
        with pytest.raises(ProtocolError, match=message):
            encode(chunk)


def test_policy_weights_bias_length_mismatch():
    w = make_weights()
    raw = raw_of(w)
    raw["f"]["params"][1] = array_record(np.zeros(5, np.float32))  # W1 is (8, 6)
    with pytest.raises(ProtocolError, match="layer 0"):
        decode(pack(raw))


def test_policy_weights_layer_chain_mismatch():
    w = make_weights()
    raw = raw_of(w)
    raw["f"]["params"][2] = array_record(np.zeros((5, 3), np.float32))  # input 5 != previous width 6
    with pytest.raises(ProtocolError, match="layer 1 input 5 != previous width 6"):
        decode(pack(raw))


def test_policy_weights_other_invalid():
    w = make_weights()
    with pytest.raises(ProtocolError, match=r"5 arrays are not hidden layers of \[W, b\] and a head"):
        encode(dataclasses.replace(w, params=w.params[:-1]))
    with pytest.raises(ProtocolError, match="layer 0"):
        encode(dataclasses.replace(w, params=[w.params[1], w.params[1]]))   # W given as rank 1
    with pytest.raises(ProtocolError, match="dropout"):
        encode(dataclasses.replace(w, dropout=1.0))
    raw = raw_of(w)
    raw["f"]["params"][0] = array_record(np.zeros((2, 2, 2), np.float32))
    with pytest.raises(ProtocolError, match="params"):
        decode(pack(raw))
    raw = raw_of(w)
    raw["f"]["params"][0] = array_record(w.params[0].astype(np.float64))
    with pytest.raises(ProtocolError, match="dtype"):
        decode(pack(raw))


def layer_norm_weights() -> m.PolicyWeights:
    """:func:`make_weights` with a LayerNorm's gain and shift after each hidden layer's W and b."""
    w = make_weights()
    rng = np.random.default_rng(2)
    params = [*w.params[:2], *rng.normal(size=(2, 6)).astype(np.float32), *w.params[2:4],
              *rng.normal(size=(2, 3)).astype(np.float32), *w.params[4:]]
    return dataclasses.replace(w, params=params, layer_norm=True)


def test_policy_weights_with_layer_norm_travel_and_wrong_layouts_are_named():
    w = layer_norm_weights()
    back = decode(encode(w), m.PolicyWeights)
    assert back.layer_norm and len(back.params) == 10
    for got, want in zip(back.params, w.params, strict=True):
        np.testing.assert_array_equal(got, want)
    with pytest.raises(ProtocolError, match=r"layer 1 has W \(6,\).*sent as layer_norm = false\?"):
        encode(dataclasses.replace(w, layer_norm=False))
    with pytest.raises(ProtocolError, match=r"layer 0's LayerNorm gain \(6, 3\).*sent as layer_norm = true\?"):
        encode(dataclasses.replace(make_weights(), layer_norm=True))
    short = [*w.params[:3], w.params[3][:5], *w.params[4:]]
    with pytest.raises(ProtocolError, match=r"layer 0's LayerNorm gain \(6,\) and shift \(5,\) do not match its width 6"):
        encode(dataclasses.replace(w, params=short))
    with pytest.raises(ProtocolError, match=r"9 arrays are not hidden layers of \[W, b, gain, shift\]"):
        encode(dataclasses.replace(w, params=w.params[:-1]))
    raw = raw_of(w)
    del raw["f"]["layer_norm"]
    with pytest.raises(ProtocolError, match="fields"):
        decode(pack(raw))


def test_episode_and_eval_cross_checks():
    with pytest.raises(ProtocolError, match="expert_steps"):
        encode(dataclasses.replace(SAMPLES["EpisodeSummary"](), expert_steps=251))
    ev = SAMPLES["EvalResult"]()
    with pytest.raises(ProtocolError, match="no episodes"):
        encode(dataclasses.replace(ev, returns=np.zeros(0, np.float32)))
    with pytest.raises(ProtocolError, match=r"unknown outcomes \['crash'\]"):
        encode(dataclasses.replace(ev, outcomes={"success": 1.0, "crash": 1.0}))


@pytest.mark.parametrize("value", [-0.1, 1.5])
def test_chunk_discount_outside_unit_interval(value):
    chunk = make_chunk()
    chunk.discount[2] = value
    with pytest.raises(ProtocolError, match="discount"):
        encode(chunk)


@pytest.mark.parametrize("code", [-1, len(m.SOURCES)])
def test_chunk_source_outside_the_known_sources(code):
    chunk = make_chunk()
    chunk.source[1] = code
    with pytest.raises(ProtocolError, match="source outside"):
        encode(chunk)
    raw = raw_of(make_chunk())
    source = make_chunk().source.copy()
    source[1] = code
    raw["f"]["source"] = array_record(source)
    with pytest.raises(ProtocolError, match="source outside"):
        decode(pack(raw))


def test_every_source_code_round_trips():
    chunk = make_chunk(n=len(m.SOURCES))
    chunk.source[:] = np.arange(len(m.SOURCES))
    np.testing.assert_array_equal(decode(encode(chunk), m.TransitionChunk).source, np.arange(len(m.SOURCES)))


@pytest.mark.parametrize("source", ["nobody", "noisy(heuristic)", ""])
def test_reply_source_is_a_source(source):
    """A reply names who answered: one of the sources; the agent's own action never intervenes."""
    raw = raw_of(SAMPLES["InterventionReply"]())
    raw["f"]["source"] = source
    with pytest.raises(ProtocolError, match="'source'"):
        decode(pack(raw))
    for ok in m.SOURCES[1:]:
        raw["f"]["source"] = ok
        assert decode(pack(raw), m.InterventionReply).source == ok
    raw["f"]["source"], raw["f"]["intervene"] = "agent", True
    with pytest.raises(ProtocolError, match="agent's own action"):
        decode(pack(raw))
    raw["f"]["intervene"] = False
    assert decode(pack(raw), m.InterventionReply).source == "agent"
