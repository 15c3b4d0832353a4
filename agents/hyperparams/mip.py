"""PPO hyperparameters for the Mobile Inverted Pendulum robot (6 states, eq. ``lin_model1``).

Scale (measured from the paper's start and 6 random starts, 50 s, dt = 2 ms): always-update
makes 25000 updates with ``J`` about 13.5; the paper's rule at the paper's sigma = 1e-4 updates
at almost every check instant (about 24800 updates).  Episodes are long (25000 steps), so
training uses a coarser check period and shorter episodes.
"""

from etc_gym.agents.hyperparams.base import PPOHyperparams

HYPERPARAMS = PPOHyperparams(
    plant="mip",
    total_timesteps=600_000,
    update_cost=0.01,
    train_env={
        # 10x the plant's 2 ms: the closed-loop time constants are 0.5-2 s.
        "dt": 0.02,
        # 20 s episodes (1000 decisions) from the plant's initial distribution (upright, at rest,
        # within 3 m): the approach to the origin, where most of J is made, happens in them.
        "horizon": 20.0,
        # J per 20 ms is ~5e-3 at the start: with state_cost 3 one update is worth less than a
        # training period of state cost.
        "state_cost": 3.0,
        "failure_penalty": 10.0,
        # The holding error |x(t_i) - x|^2 dt priced: without it PPO held the input through the
        # approach (the state cost barely notices) and was dominated by time-triggered control
        # at its own rate on D (0.012 against 2.9e-4 over 5 seeds).  Scale, measured over 20 s
        # from 64 starts: periodic updates every 4 / 8 training periods accumulate 0.004 / 0.014
        # of |e|^2 dt per episode for 2.5 / 1.25 of update cost, so 300 makes a period near 4-8
        # (80-160 ms) the break-even and lets events come where the state moves fastest.
        # Seed 0: 790 updates, D 6.3e-5 against 1.6e-4 for time-triggered at its rate (1000: 973
        # updates, D 5.5e-5 against 1.1e-4).
        "error_cost": 300.0,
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
    # A validation run is 25000 lockstep steps: evaluate rarely.
    eval_freq=200_000,
    checkpoint_freq=50_000,
    n_validation_states=4,
    n_test_states=6,
    notes="dt 20 ms / 20 s episodes for training; evaluation at the plant's 2 ms / 50 s.",
)

EVENT_HYPERPARAMS = PPOHyperparams(
    plant="mip",
    decisions="event",
    # The MIP's approach forces an update at most check periods (holding and updating both let V
    # grow there, and the shield updates): about 800 of the best-known schedule's updates over 50 s
    # are forced, so an episode is ~1000 decisions of which ~200 are choices.
    total_timesteps=200_000,
    update_cost=1.0,
    shield_rho=0.0,
    hold_mode="fraction",
    lookahead=True,
    # Holds of at most 5 s: the certified holds near the origin are below 2 s (measured from the
    # reference start).
    max_hold=5.0,
    train_env={
        "dt": 0.002,
        # 20 s episodes (the approach and the first seconds near the origin) for more episodes
        # per budget; evaluation runs the plant's 50 s.
        "horizon": 20.0,
        # J per second is ~10x Example 1's at the start: a small weight keeps it from dominating.
        "state_cost": 1.0,
        "failure_penalty": 100.0,
    },
    n_envs=16,
    n_steps=256,
    batch_size=1024,
    n_epochs=4,
    learning_rate=3e-4,
    gamma=0.999,
    gae_lambda=0.95,
    ent_coef=0.01,
    net_arch=(64, 64),
    normalize_observation=True,
    normalize_reward=True,
    eval_freq=50_000,
    checkpoint_freq=25_000,
    n_validation_states=4,
    n_test_states=6,
    notes="event level: one decision per update (a fraction of the certified hold), behind the shield, 2 ms / 20 s.",
)
