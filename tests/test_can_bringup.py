"""Bring-up tools and bad input: `itbot can scan|check`, the dry run, dictionary mismatches, and the
one-line exit-2 errors of `itbot can` and `itbot rt --plant can` (the commands run in-process).

The dictionary mismatches are edits of the EPOS4 test dictionary (an object removed, a unit
changed), the kind of difference a wrong or outdated vendor file shows.
"""

import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
from canopen.objectdictionary import ODRecord, ODVariable

from drivers.can.cia402 import EDS_PATH
from drivers.can.config import default_can_config, load_can_config
from drivers.can.dictionary import import_xdd, load_dictionary, variables
from drivers.can.plant import CanPlant
from drivers.can.profiles import GENERIC
from drivers.can.virtual_drive import EPOS4_DICTIONARY, VirtualDrives
from itbot.cli import main
from rt_core.plant import PlantError

EPOS4_XDD = Path(EPOS4_DICTIONARY).read_text()


@pytest.fixture
def channel(request):
    return f"bringup-{request.node.name}"[:60]


def itbot(capsys, *argv):
    """(exit status, stdout lines, stderr lines) of `itbot ARGV`."""
    status = main(list(argv))
    out, err = capsys.readouterr()
    return status, out.splitlines(), err.splitlines()


def rt_options(tmp_path):
    """`itbot rt` for at most a second, quiet, on private ipc endpoints."""
    return ["--quiet", "--duration", "1", "--command-endpoint", f"ipc://{tmp_path}/cmd",
            "--telemetry-endpoint", f"ipc://{tmp_path}/tm"]


def write(tmp_path, name, text):
    f = tmp_path / name
    f.write_text(text)
    return str(f)


def epos4_config(tmp_path, xdd_text=EPOS4_XDD, extra=""):
    """A configuration naming the (possibly edited) EPOS4 dictionary for both joints."""
    xdd = write(tmp_path, "EPOS4.xdd", xdd_text)
    text = f'[joint1]\ndictionary = "{xdd}"\n{extra}[joint2]\ndictionary = "{xdd}"\n'
    return write(tmp_path, "can.toml", text)


def test_scan_lists_the_drives_and_their_profile(capsys, channel):
    status, out, err = itbot(capsys, "can", "scan", "--virtual-drive", "maxon-epos4", "--channel", channel,
                             "--listen", "0.2")
    assert status == 0 and not err
    assert out[0].startswith(f"virtual channel '{channel}' at 1000000 bit/s: 2 node(s) asked")
    for node, line in zip((1, 2), out[1:], strict=True):
        assert line.startswith(f"node   {node}: boot-up; device type 0x00020192, vendor 0x000000FB, product "
                               "0x61500000") and line.endswith("profile maxon-epos4")


def test_scan_reports_a_silent_node(capsys, channel):
    status, out, _ = itbot(capsys, "can", "scan", "--channel", channel, "--listen", "0", "--nodes", "5")
    assert status == 0 and out[1].startswith("node   5: not heard; no SDO answer")


def test_check_and_dry_run_against_maxons_dictionary(capsys, channel, tmp_path):
    cfg = epos4_config(tmp_path, extra="max_torque_nm = 1.0\n")
    status, out, err = itbot(capsys, "can", "check", "--config", cfg, "--virtual-drive", "maxon-epos4",
                             "--channel", channel, "--dry-run")
    assert status == 0 and not err
    summary = [line for line in out if line.startswith("joint")]
    assert len(summary) == 2 and all(line.endswith(": OK") and "maxon-epos4" in line for line in summary)
    writes = [line.split()[4] for line in out if line.startswith("  SDO write node 1 ")]
    assert writes[:4] == ["0x6060:00", "0x60C2:01", "0x60C2:02", "0x1005:00"]
    assert "0x3001:02" in writes and "0x1006:00" not in writes and "0x6072:00" not in writes
    assert writes[-2:] == ["0x1017:00", "0x1016:01"]
    assert "  SDO write node 1 0x3001:02 = 387  (output current limit 387 mA = 1 N m at the joint)" in out
    # the holding brake of the default parameters (25 ms each way), sequenced by the drive itself
    brake = "  SDO write node 1 0x3151:01 = 24  (digital output 1: holding brake (the drive switches it))"
    assert brake in out
    assert "  SDO write node 2 0x3158:01 = 25  (holding brake rise time 25 ms)" in out
    assert "0x3158:02" in writes and "0x60FE:01" not in writes
    # every PDO record the XDD has: RPDO1 and TPDO1 mapped, the other six invalidated
    assert sum(w in ("0x1400:01", "0x1401:01", "0x1402:01", "0x1403:01", "0x1800:01", "0x1801:01",
                     "0x1802:01", "0x1803:01") for w in writes) == 2 * 2 + 6


@pytest.mark.parametrize("edit, message", [
    (("<index>0x3001</index><subIndex>0x05</subIndex>", "<index>0x3001</index><subIndex>0x06</subIndex>"),
     "joint1 (node 1) 0x3001:05 Torque constant: not in {xdd}, but the maxon-epos4 profile reads it"),
    (('uniqueID="UNIT_AXIS_Torque"><unit uniqueID="UNIT_AXIS_Torque_1"><multiplier>0.001',
      'uniqueID="UNIT_AXIS_Torque"><unit uniqueID="UNIT_AXIS_Torque_1"><multiplier>1'),
     "joint1 (node 1) 0x6076 Motor rated torque: the maxon-epos4 profile reads it in 0.001 mNm; {xdd} says "
     "UNSIGNED32, rw, not PDO-mappable, unit 1 mNm"),
    (('<index>0x6071</index><subIndex>0x00</subIndex><label lang="en">Target torque</label><dataType><type>'
      'INTEGER16</type></dataType><flagsIDRef uniqueIDRef="AT_RW_RXPDO" />',
      '<index>0x6071</index><subIndex>0x00</subIndex><label lang="en">Target torque</label><dataType><type>'
      'INTEGER16</type></dataType><flagsIDRef uniqueIDRef="AT_RW" />'),
     "joint1 (node 1) 0x6071 Target torque: the master maps it into an RPDO; {xdd} says INTEGER16, rw, not "
     "PDO-mappable"),
    (("<subIndex>0x01</subIndex><label lang=\"en\">Holding brake rise time</label>",
      "<subIndex>0x03</subIndex><label lang=\"en\">Holding brake rise time</label>"),
     "joint1 (node 1) 0x3158:01 Holding brake rise time: not in {xdd}, but the maxon-epos4 profile writes "
     "it"),
    # maxon's files describe the EtherCAT variant too: an object flagged not available on CAN is missing
    (('<label lang="en">Torque constant</label><dataType><type>UNSIGNED32</type></dataType><flagsIDRef '
      'uniqueIDRef="AT_RW_BACKUP" />', '<label lang="en">Torque constant</label><dataType><type>UNSIGNED32'
      '</type></dataType><flagsIDRef uniqueIDRef="AT_NO_CAN_RO" />'),
     "joint1 (node 1) 0x3001:05 Torque constant: {xdd} has it for EtherCAT only (not available on CAN), but "
     "the maxon-epos4 profile reads it"),
])
def test_a_dictionary_mismatch_is_one_line_before_any_torque(capsys, channel, tmp_path, edit, message):
    cfg = epos4_config(tmp_path, EPOS4_XDD.replace(*edit))
    xdd = str(tmp_path / "EPOS4.xdd")
    status, out, err = itbot(capsys, "can", "check", "--config", cfg, "--virtual-drive", "maxon-epos4",
                             "--channel", channel)
    assert status == 2 and not out and len(err) == 1
    assert err[0].startswith("itbot can: error: can plant: " + message.format(xdd=xdd))
    status, out, err = itbot(capsys, "rt", "--plant", "can", "--can-config", cfg, "--virtual-drive",
                             "maxon-epos4", "--can-channel", channel + "-rt", *rt_options(tmp_path))
    assert status == 2 and len(err) == 1 and message.format(xdd=xdd) in err[0]
    # and in the plant: no NMT start, no controlword, the drives untouched
    drives = VirtualDrives(channel=channel + "-plant", device="maxon-epos4")
    drives.start_thread()
    try:
        with pytest.raises(PlantError, match="0x"):
            cfg = load_can_config(cfg).with_changes(channel=channel + "-plant")
            CanPlant(config=cfg, drives=drives).open()
        assert all(a.nmt == 0x7F and not a.commands and a.mode == 1 for a in drives.axes)
    finally:
        drives.close()


@pytest.mark.parametrize("toml, message", [
    ('[joint1]\nprofile = "epos5"\n',
     "[joint1] profile = 'epos5': unknown drive profile; valid: maxon-epos4, cia402-generic"),
    ("[joint2]\nnode_id = 1\n", "[joint1] and [joint2] node_id = 1: each drive needs its own node id"),
    ('[joint1]\nprofile = "maxon-epos4"\n', "joint1 (node 1) is configured as maxon-epos4 but reports device "
                                            "type 0x00020192, vendor 0x00000000"),
    ("sdo_timeout_s = 0.05\n", "no SDO answer from joint1 (node 1) for 0x1000"),
])
def test_bad_input_is_one_line_and_exit_2(capsys, channel, tmp_path, toml, message):
    cfg = write(tmp_path, "can.toml", toml)
    drive = [] if "SDO answer" in message else ["--virtual-drive"]
    for argv in (["can", "check", "--config", cfg, "--channel", channel, *drive],
                 ["rt", "--plant", "can", "--can-config", cfg, "--can-channel", channel + "-rt", *drive,
                  *rt_options(tmp_path)]):
        status, out, err = itbot(capsys, *argv)
        assert status == 2 and len(err) == 1 and message in err[0], err  # no stray library lines
        assert "Transfer aborted" not in err[0]


def test_a_node_that_does_not_answer_leaves_the_other_drive_untouched(channel):
    """Joint 2 configured on a node nobody answers: refused before anything is written to joint 1."""
    drives = VirtualDrives(channel=channel, device="maxon-epos4")  # nodes 1 and 2
    drives.start_thread()
    try:
        cfg = default_can_config().with_changes(channel=channel, sdo_timeout_s=0.05)
        j1, j2 = cfg.joints
        cfg = cfg.with_changes(joints=(j1, replace(j2, node_id=3)))
        with pytest.raises(PlantError, match=r"no SDO answer from joint2 \(node 3\) for 0x1000"):
            CanPlant(config=cfg, drives=drives).open()
        axis = drives.axes[0]
        assert axis.nmt == 0x7F and not axis.commands and axis.mode == 1 and axis.consumer is None
        assert axis.stored(0x1017, 0) == 0 and axis.stored(0x1400, 1) == 0x201  # as powered up
    finally:
        drives.close()


BAD_INPUT = {  # file name -> (its text, the CAN configuration's extra line, the one error line)
    "profile": ("", '[joint1]\nprofile = "epos5"\n',
                "[joint1] profile = 'epos5': unknown drive profile; valid: maxon-epos4, cia402-generic"),
    "xdd": ("not xml", '[joint1]\ndictionary = "drive.xdd"\n',
            "[joint1] dictionary: {dir}/drive.xdd: not a readable XDD file"),
    "eds": ("[no such section", '[joint1]\ndictionary = "drive.eds"\n',
            "[joint1] dictionary: {dir}/drive.eds: not a readable EDS file"),
    "silent": ("", "sdo_timeout_s = 0.05\n", "no SDO answer from joint1 (node 1) for 0x1000"),  # no drives
    "same-node": ("", "[joint2]\nnode_id = 1\n",
                  "[joint1] and [joint2] node_id = 1: each drive needs its own node id"),
}


def test_bad_input_from_the_command_line(tmp_path):
    """`itbot can check` and `itbot rt --plant can` as a user runs them (separate processes, emulated
    EPOS4 on the virtual bus): one line on stderr naming the problem, nothing on stdout, exit 2."""
    runs = {}
    for case, (text, toml, _) in BAD_INPUT.items():
        folder = tmp_path / case
        folder.mkdir()
        for name in ("drive.xdd", "drive.eds"):
            (folder / name).write_text(text)
        cfg = write(folder, "can.toml", toml)
        for command in (["can", "check", "--config", cfg, "--channel", case],
                        ["rt", "--plant", "can", "--can-config", cfg, "--can-channel", case,
                         *rt_options(folder)]):
            drives = [] if case == "silent" else ["--virtual-drive", "maxon-epos4"]
            runs[case, command[0]] = subprocess.Popen(
                [sys.executable, "-m", "itbot", *command, *drives],
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=folder)
    for (case, command), process in runs.items():
        out, err = process.communicate(timeout=120)
        message = BAD_INPUT[case][2].format(dir=tmp_path / case)
        assert process.returncode == 2 and out == "" and len(err.splitlines()) == 1, (case, command, err)
        assert err.startswith(f"itbot {command}: error: ") and message in err, (case, command, err)


@pytest.mark.parametrize("text", ["not xml at all", "<ProfileContainer><Profile/></ProfileContainer>"])
def test_an_unreadable_dictionary_is_one_line(capsys, tmp_path, text):
    cfg = epos4_config(tmp_path, text)
    status, _, err = itbot(capsys, "can", "check", "--config", cfg)
    assert status == 2 and len(err) == 1 and f"[joint1] dictionary: {tmp_path / 'EPOS4.xdd'}: " in err[0]


def test_cia311_xdd_and_eds_give_the_same_dictionary(tmp_path):
    """The standard XDD dialect (CiA 311 CANopenObjectList) through our importer and our EDS through
    canopen are the same dictionary, and one check judges both."""
    eds = load_dictionary(EDS_PATH)
    body = "".join(cia311_object(obj) for obj in eds.values())
    xdd = write(tmp_path, "itbot_drive.xdd",
                '<?xml version="1.0"?><ISO15745ProfileContainer xmlns="http://www.canopen.org/xml/1.1">'
                "<ISO15745Profile><ProfileBody><ApplicationLayers><CANopenObjectList>" + body
                + "</CANopenObjectList></ApplicationLayers></ProfileBody></ISO15745Profile>"
                "</ISO15745ProfileContainer>")
    from_xdd = import_xdd(xdd)
    cfg = default_can_config().with_changes(velocity_tpdo=True)
    assert GENERIC.check_dictionary(from_xdd, cfg, "joint1", "x") == []
    assert GENERIC.check_dictionary(eds, cfg, "joint1", "x") == []
    assert sorted(from_xdd) == sorted(eds)
    for a, b in zip(variables(eds), variables(from_xdd), strict=True):
        assert (a.index, a.subindex, a.data_type, a.access_type, a.pdo_mappable, a.default) == \
            (b.index, b.subindex, b.data_type, b.access_type, b.pdo_mappable, b.default)
    broken = write(tmp_path, "broken.xdd", Path(xdd).read_text().replace('index="6076"', 'index="6079"'))
    assert GENERIC.check_dictionary(import_xdd(broken), cfg, "joint1", "broken.xdd") == [
        "joint1 0x6076 Motor rated torque: not in broken.xdd, but the cia402-generic profile reads it"]


def cia311_object(obj):
    """One EDS object as a CiA 311 <CANopenObject> (a writer on the test side only)."""
    if isinstance(obj, ODVariable):
        return f'<CANopenObject index="{obj.index:04X}" {_attributes(obj)}/>'
    subs = "".join(f'<CANopenSubObject subIndex="{v.subindex:02X}" {_attributes(v)}/>' for v in obj.values())
    kind = 9 if isinstance(obj, ODRecord) else 8
    head = f'<CANopenObject index="{obj.index:04X}" name="{obj.name}" objectType="{kind}">'
    return f"{head}{subs}</CANopenObject>"


def _attributes(var):
    default = "" if var.default is None else f' defaultValue="{var.default}"'
    return (f'name="{var.name}" objectType="7" dataType="{var.data_type:04X}" accessType="{var.access_type}" '
            f'PDOmapping="{"optional" if var.pdo_mappable else "no"}"{default}')


@pytest.mark.parametrize("controller, message", [
    ('preset = "smooth-hold"\n', "the can plant reports no hall-edge timestamps"),
    ('measurement = "counts"\nforce_comp = true\n', "the can plant has no handle force sensor"),
])
def test_a_controller_needing_what_the_drives_do_not_report_is_refused(capsys, channel, tmp_path, controller,
                                                                       message):
    """Hall-edge timestamps and the handle force sensor exist on the simulated plants only: a controller
    that reads them is refused on CAN before anything is enabled, in one line."""
    cfg = write(tmp_path, "rt.toml", "[controller]\n" + controller)
    status, out, err = itbot(capsys, "rt", "--plant", "can", "--virtual-drive", "--can-channel", channel,
                             "--config", cfg, *rt_options(tmp_path))
    assert status == 2 and len(err) == 1 and message in err[0], err
