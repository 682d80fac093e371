"""Typed request/reply protocols on the bus: one client and one server helper per protocol.

Each module holds both sides of one protocol so that every service imports the same code (services never
import each other): the client is a small class over `common.bus.Bus`; the server side turns a handler
function over typed messages into a `Bus.serve` handler that decodes and validates the request, calls the
function and encodes its reply. A request that does not decode, or that the handler refuses with one of
its expected errors, gets a reply with ``ok=False`` and a ``detail`` naming the field and value; it never
reaches the transport as an error and never stops the server.

* `jobs`: the labeler's durable job queue (claim, heartbeat, complete, fail).
* `crops`: stored crops, page by page (a job's samples or given proposal ids).
* `registry`: the trainer's model registry (list, show, promote, rollback) and chunked weights download.
* `features`: a recognizer's [fc7_RGB, fc7_D] features of a batch of crops.
* `labeler_api`: the labeler API's other verbs (ingest, label, list, report, ...): `Ack` on the wire, its
  ``data`` typed per verb.
* `control`: a recognizer's control (status, rollback, deploy): `Ack` on the wire, data `RecognizerState`.

docs/PROTOCOL.md documents the messages and keys.
"""
