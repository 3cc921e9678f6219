"""Learning algorithms behind one interface, so the jitted simulator loop and the host loop
(gymnasium envs, the real robot) run any of them with the same functions.

An algorithm is a frozen object with pure methods:
  init(key) -> state
  act(state, obs, key, env_steps) -> (action, extras)  (batched obs, actions in [-1, 1])
  observe(state, transition, key, env_steps) -> (state, metrics)   (store, then learn)
  eval_act(state, obs, key) -> action                  (deterministic; `key` for a random draw
                                                        inside it, e.g. the basic controller's motor)
and optionally: eval_policies (a dict prefix -> eval_act-like function; IPK: the fused controller
and the actor alone), q_value(state, obs, action) (the critics' min, for the over-estimation check),
exploration_steps (env steps left out of the comparison's training return).
`transition` is a dict of batched arrays: obs, action, reward, next_obs, done (terminated), and
`extras`, whatever `act` returned beside the action (e.g. the basic and uniform actions of IPK's
exploration). `metrics` holds scalars and an `updated` flag (1.0 where gradient updates ran).
"""
