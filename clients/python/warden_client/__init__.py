"""Warden's Python client: write and upload datasets, train, watch, and act.

    from warden_client import Client
    c = Client("http://127.0.0.1:8080", grpc="127.0.0.1:50051", token_file="admin.token")
    ds = c.upload(c.write_dataset("walk.mcap", episodes=eps, observation_space=obs, action_space=act))
    job = c.wait(c.submit("sdqc", ds, {"preset": "tiny"}, seed=0))
    print(c.act(job.policy, observation).action)
"""
from .client import Client, Episode
from .dataset import TOPIC, Written, write_dataset
from .errors import (Conflict, DeadlineExceeded, Internal, InvalidArgument, NotFound, PayloadTooLarge,
                     PermissionDenied, ResourceExhausted, Unauthenticated, Unavailable, UnsupportedMediaType,
                     WardenError)
from .records import Action, Alias, Box, Candidate, Dataset, Discrete, Job, JobEvent, Policy, Summary, Transition

__version__ = "0.1.0"

__all__ = [
    "Action", "Alias", "Box", "Candidate", "Client", "Conflict", "Dataset", "DeadlineExceeded", "Discrete",
    "Episode", "Internal", "InvalidArgument", "Job", "JobEvent", "NotFound", "PayloadTooLarge",
    "PermissionDenied", "Policy", "ResourceExhausted", "Summary", "TOPIC", "Transition", "Unauthenticated",
    "Unavailable", "UnsupportedMediaType", "WardenError", "Written", "write_dataset",
]
