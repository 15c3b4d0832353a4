"""PPO hyperparameters for Example 2 (eq. ``sys_ex2``, 3 states, approximate manifolds only).

Scale (the 12 comparison states, 20 s at the plant's 2 ms check period): always-update makes
10000 updates; the paper's rule (``sigma_sf``, sigma = 0.03, ``h^a_2``) about 720 updates with
mean inter-event time ~28 ms; time-triggered control with a 0.5 s period is still stable with
``J`` within 1 % (measured at 10 ms).
"""

from etc_gym.agents.hyperparams.base import PPOHyperparams

HYPERPARAMS = PPOHyperparams(
    plant="example2",
    total_timesteps=600_000,
    update_cost=0.01,
    train_env={
        # 10x the plant's 2 ms: hold times that matter are 0.1-1 s (5-50 decisions).
        "dt": 0.02,
        # 10 s episodes from the plant's initial distribution (between the paper's P1 and P2).
        "horizon": 10.0,
        # J is ~3x Example 1's per second; state_cost 100 (Example 1's choice) made PPO update
        # almost as often as the paper's rule (measured), so the state term is weighted less.
        "state_cost": 20.0,
        "failure_penalty": 10.0,
    },
    n_envs=16,
    n_steps=256,
    batch_size=1024,
    n_epochs=4,
    learning_rate=3e-4,
    # 1 / (1 - gamma) = 100 steps of 20 ms = 2 s.
    gamma=0.99,
    gae_lambda=0.95,
    ent_coef=0.0,
    net_arch=(64, 64),
    normalize_observation=True,
    normalize_reward=True,
    eval_freq=100_000,
    checkpoint_freq=50_000,
    n_validation_states=8,
    n_test_states=10,
    notes="dt 20 ms / 10 s episodes for training; evaluation at the plant's 2 ms / 20 s.",
)

EVENT_HYPERPARAMS = PPOHyperparams(
    plant="example2",
    decisions="event",
    # One decision per update: 20 s episodes need 30-50 of them (the greedy certified rule about
    # 45), so 100k decisions are some 2500 episodes.
    total_timesteps=100_000,
    # Updates are what is counted: one costs 1, in the reward's own unit.
    update_cost=1.0,
    shield_rho=0.0,
    # As Example 1's: fractions of the certified hold, with what each leads to one update ahead.
    hold_mode="fraction",
    lookahead=True,
    train_env={
        # The plant's own check period and horizon: the trigger is used as trained.
        "dt": 0.002,
        "horizon": 20.0,
        # J is ~3x Example 1's per second: state_cost 3 weighs it about as Example 1's 10 does.
        "state_cost": 3.0,
        "failure_penalty": 100.0,
    },
    n_envs=16,
    n_steps=64,
    batch_size=256,
    n_epochs=10,
    learning_rate=3e-4,
    # Per decision, close to 1: a policy of many short holds must not look as cheap as few long ones.
    gamma=0.999,
    gae_lambda=0.95,
    ent_coef=0.01,
    net_arch=(64, 64),
    normalize_observation=True,
    normalize_reward=True,
    eval_freq=20_000,
    checkpoint_freq=10_000,
    n_validation_states=8,
    n_test_states=10,
    notes="event level: one decision per update (a fraction of the certified hold), behind the shield, at 2 ms / 20 s.",
)
