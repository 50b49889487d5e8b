"""Signed trees and the coordinate-map checks at load (issue 22, item 5).

A checksum detects damage, not forgery: whoever edits a tree recomputes it. The attack of
the issue: a finite but hostile coordinates map (a sawtooth) with a recomputed checksum
passed ``check`` and ``run`` and drove the piston to the end stop. Now the map must be a
curve a tube can follow (inside the box, monotone in pieces, bounded slope), and a runtime
given trusted public keys accepts only a tree signed by one of them.
"""
from __future__ import annotations

import os

import numpy as np
import pytest

from partition_tools.cli import main as partition_main
from runtime.coordinates import MAX_STEP, AxisOffset
from runtime.errors import ArtifactError, SignatureError
from runtime.hashing import artifact_checksum
from runtime.signing import SigningKey, TrustedKeys, generate_key_pair
from runtime.tree import TreeArtifact
from runtime.tree_io import atomic_savez, read_npz
from support import SHIPPED_TREE, offset_map, random_tree

pytest.importorskip("nacl")


@pytest.fixture(scope="module")
def keys(tmp_path_factory):
    """Two key pairs: (secret, public) of the builder and of someone else."""
    d = tmp_path_factory.mktemp("keys")
    mine = generate_key_pair(d / "builder.key")[:2]
    other = generate_key_pair(d / "other.key")[:2]
    return mine, other


def _signed(tmp_path, secret, tree=None):
    tree = tree if tree is not None else random_tree(3, coordinates=offset_map(3))
    return tree.sign(SigningKey(secret), tmp_path / "signed.npz"), tree


def _forge(src, dst, edit) -> None:
    """Rewrite the arrays of ``src`` with ``edit`` and a recomputed checksum (the signature kept)."""
    d = read_npz(src)
    edit(d)
    arrays = {k: v for k, v in d.items() if k not in ("header", "checksum", "signature")}
    d["checksum"] = np.frombuffer(artifact_checksum(d["header"].tobytes(), arrays).encode("ascii"), np.uint8)
    atomic_savez(dst, d)


def _flip_first_move(d) -> None:
    u = d["leaf_sequence"].copy()
    u[0, :] = 3 if u[0, 0] != 3 else 1
    d["leaf_sequence"], d["leaf_u"] = u, u[:, 0].copy()


def test_a_signed_tree_is_the_same_tree_and_verifies_against_its_key(tmp_path, keys):
    (secret, public), _ = keys
    path, tree = _signed(tmp_path, secret)
    loaded = TreeArtifact.load(path, TrustedKeys([public]))
    assert loaded.signed_by == SigningKey(secret).key_id == loaded.signature.key_id
    assert loaded.checksum == tree.checksum
    X = np.random.default_rng(0).uniform([0, -2, 10], [1, 2, 20], (500, 3))
    assert np.array_equal(loaded.evaluate_many(X), tree.evaluate_many(X))
    # without trusted keys the signature is read, not checked
    plain = TreeArtifact.load(path)
    assert plain.signature == loaded.signature and plain.signed_by is None


def test_a_forged_tree_with_a_recomputed_checksum_loads_but_is_refused_when_keys_are_trusted(tmp_path, keys):
    (secret, public), _ = keys
    path, _ = _signed(tmp_path, secret)
    forged = tmp_path / "forged.npz"
    _forge(path, forged, _flip_first_move)
    assert TreeArtifact.load(forged).leaf_u[0] != TreeArtifact.load(path).leaf_u[0]  # the checksum passes
    with pytest.raises(SignatureError, match="does not verify"):
        TreeArtifact.load(forged, TrustedKeys([public]))


def test_unsigned_and_foreign_signed_trees_are_refused(tmp_path, keys):
    (_, public), (other_secret, _) = keys
    unsigned = random_tree(4).save(tmp_path / "unsigned.npz")
    with pytest.raises(SignatureError, match="not signed"):
        TreeArtifact.load(unsigned, TrustedKeys([public]))
    foreign, _ = _signed(tmp_path, other_secret)
    with pytest.raises(SignatureError, match="not a trusted key"):
        TreeArtifact.load(foreign, TrustedKeys([public]))


def test_a_stripped_signature_copied_onto_another_tree_does_not_verify(tmp_path, keys):
    (secret, public), _ = keys
    path, _ = _signed(tmp_path, secret)
    sig = read_npz(path)["signature"]
    other = random_tree(5).save(tmp_path / "other.npz")
    d = read_npz(other)
    d["signature"] = sig
    atomic_savez(other, d)
    with pytest.raises(SignatureError, match="does not verify"):
        TreeArtifact.load(other, TrustedKeys([public]))


@pytest.mark.parametrize("payload, match", [
    (b"not json", "not valid JSON"),
    (b'{"scheme": "rsa", "key_id": "00", "signature": "00"}', "scheme 'rsa'"),
    (b'{"scheme": "ed25519", "key_id": "x", "signature": "y"}', "hex digits"),
    (b'[1, 2]', "string fields"),
])
def test_a_malformed_signature_array_is_refused_even_without_trusted_keys(tmp_path, payload, match):
    path = random_tree(6).save(tmp_path / "t.npz")
    d = read_npz(path)
    d["signature"] = np.frombuffer(payload, np.uint8)
    atomic_savez(path, d)
    with pytest.raises(SignatureError, match=match):
        TreeArtifact.load(path)


@pytest.mark.parametrize("text, mode, match", [
    ("ed25519-public-key " + "ab" * 32 + "\n", 0o600, "expected an ed25519-secret-key file"),
    ("ed25519-secret-key " + "ab" * 31 + "\n", 0o600, "64 lowercase hex digits"),
    ("ed25519-secret-key " + "AB" * 32 + "\n", 0o600, "64 lowercase hex digits"),
    ("ed25519-secret-key " + "ab" * 32 + "\n", 0o644, "accessible by group or others"),
    ("ed25519-secret-key " + "ab" * 32 + "\ned25519-secret-key " + "cd" * 32 + "\n", 0o600, "found 2"),
    ("rsa-key abc\n", 0o600, "expected 'ed25519-secret-key"),
    ("", 0o600, "found 0"),
])
def test_bad_secret_key_files_are_one_line_errors(tmp_path, text, mode, match):
    p = tmp_path / "k"
    p.write_text(text)
    os.chmod(p, mode)
    with pytest.raises(SignatureError, match=match):
        SigningKey(p)


def test_bad_trusted_key_lists_are_refused(tmp_path, keys):
    (_, public), _ = keys
    with pytest.raises(SignatureError, match="given twice"):
        TrustedKeys([public, public])
    with pytest.raises(SignatureError, match="no key file"):
        TrustedKeys([])
    with pytest.raises(SignatureError, match="no such file|not found|does not exist"):
        TrustedKeys([tmp_path / "missing.pub"])


def test_cli_keygen_sign_and_refusals(tmp_path, capsys):
    secret = tmp_path / "k"
    assert partition_main(["keygen", "--out", str(secret)]) == 0
    assert (secret.stat().st_mode & 0o777) == 0o600
    assert partition_main(["keygen", "--out", str(secret)]) == 2          # never overwritten
    assert "never overwritten" in capsys.readouterr().err
    out = tmp_path / "shipped-signed.npz"
    assert partition_main(["sign", str(SHIPPED_TREE), "--key", str(secret), "--out", str(out)]) == 0
    tree = TreeArtifact.load(out, TrustedKeys([tmp_path / "k.pub"]))
    assert tree.checksum == TreeArtifact.load(SHIPPED_TREE).checksum
    assert partition_main(["sign", str(out), "--key", str(tmp_path / "k.pub")]) == 2
    assert "expected an ed25519-secret-key file" in capsys.readouterr().err


# --------------------------------------------------------------------------- the coordinate map
def _with_values(tree: TreeArtifact, values) -> dict:
    h = dict(tree.header)
    h["coordinates"] = dict(h["coordinates"], values=list(map(float, values)))
    return h


@pytest.mark.parametrize("make, match", [
    (lambda v: v + 1.5 * (np.arange(v.size) % 2), "changes direction"),           # a sawtooth
    (lambda v: np.r_[v[:4], v[4:] + 30.0], "outside the axis"),                  # leaves the box
    (lambda v: np.r_[10.5, 10.5 + 10.0 * (MAX_STEP + 0.05), v[2:] * 0 + 19.0], "steps by"),  # too steep
])
def test_a_hostile_coordinate_map_is_refused_at_load(tmp_path, make, match):
    tree = random_tree(7, coordinates=offset_map(7))
    values = np.array(tree.header["coordinates"]["values"])
    with pytest.raises(ArtifactError, match=match):
        TreeArtifact(tree.arrays(), _with_values(tree, make(values)))


def test_the_hostile_sawtooth_of_the_issue_fails_the_shipped_tree_at_load(tmp_path):
    """The shipped tree's map with a 100 kPa sawtooth (inside the box) and a recomputed checksum."""
    forged = tmp_path / "sawtooth.npz"

    def saw(d) -> None:
        import json
        h = json.loads(d["header"].tobytes())
        v = np.array(h["coordinates"]["values"])
        h["coordinates"]["values"] = (v + 1e5 * (np.arange(v.size) % 2)).tolist()
        d["header"] = np.frombuffer(json.dumps(h).encode(), np.uint8)

    _forge(SHIPPED_TREE, forged, saw)
    with pytest.raises(ArtifactError, match="changes direction"):
        TreeArtifact.load(forged)


def test_the_shipped_maps_pass_with_room():
    """The shipped holding-pressure curve: one turn, largest step 2.1 % of the p_A width."""
    tree = TreeArtifact.load(SHIPPED_TREE)
    c: AxisOffset = tree.coordinates
    steps = np.diff(c.values)
    assert np.abs(steps).max() < 0.1 * MAX_STEP * (tree.box_hi[c.axis] - tree.box_lo[c.axis])
    assert int(np.count_nonzero(np.diff(np.sign(steps[steps != 0])))) == 1


def test_runtime_check_and_run_accept_only_trees_signed_by_a_trusted_key(tmp_path, keys, capsys):
    """qempc-runtime check/run --trusted-key: the signed shipped tree passes (and says so); the
    unsigned one, and a forged copy with a recomputed checksum, are refused before the bus opens."""
    from runtime.cli import main as runtime_main

    (secret, public), _ = keys
    signed = TreeArtifact.load(SHIPPED_TREE).sign(SigningKey(secret), tmp_path / "signed.npz")
    assert runtime_main(["check", "--tree", str(signed), "--trusted-key", str(public)]) == 0
    assert '"signature_verified": true' in capsys.readouterr().out
    forged = tmp_path / "forged.npz"
    _forge(signed, forged, _flip_first_move)
    assert runtime_main(["check", "--tree", str(forged)]) == 0          # the checksum alone passes it
    capsys.readouterr()
    bus = ["-i", "virtual", "-c", f"signing-{os.getpid()}", "--max-cycles", "1", "-q"]
    for tree, message in ((forged, "does not verify"), (SHIPPED_TREE, "not signed")):
        assert runtime_main(["run", "--tree", str(tree), "--trusted-key", str(public), *bus]) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1
