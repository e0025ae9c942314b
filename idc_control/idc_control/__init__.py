"""Dynamic optimal tracking for Integrated Decision and Control: vehicle and prediction models, observation encoder,
constraints, actor/critic runtime, QP shield and the 10 Hz tracker node."""
