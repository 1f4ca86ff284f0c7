<?xml version="1.0" encoding="UTF-8"?>
<!--
  EtherCAT slave information (ETG.2000) of the bilateral drive: the CiA 402-style
  voltage-command drive that `bilateral hil` emulates over EtherCAT, one slave per joint
  per side (master-side joints first, then slave-side joints).  The CANopen twin of this device
  is bus/can/bilateral-drive.eds: same vendor id, product code and revision, same objects.

  The process data is the one definition in rt_ext/ecat_pdo.h (RxPDO 0x1600 in SM2, TxPDO
  0x1A00 in SM3); tests/test_ecat_emulator.py checks the entries, offsets and sizes below
  against _rt's ECAT_* values.  The emulator's SII EEPROM image is generated from this file
  (bilateral.hil.ecat_sii).  The vendor id is not ETG-assigned: this is an emulated device.

  Synchronous operation: with DC on, the drive samples its plant when the cyclic frame arrives
  and applies the command it carried at the next SYNC0 (one period later).
-->
<EtherCATInfo xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" Version="1.6">
  <Vendor>
    <Id>#x42494C41</Id>
    <Name>bilateral (emulated)</Name>
  </Vendor>
  <Descriptions>
    <Groups>
      <Group>
        <Type>BilateralDrives</Type>
        <Name>bilateral drives</Name>
      </Group>
    </Groups>
    <Devices>
      <Device Physics="YY">
        <Type ProductCode="#x00000402" RevisionNo="#x00010000">bilateral drive</Type>
        <Name>bilateral drive emulator</Name>
        <GroupType>BilateralDrives</GroupType>
        <Profile>
          <ProfileNo>402</ProfileNo>
        </Profile>
        <Fmmu>Outputs</Fmmu>
        <Fmmu>Inputs</Fmmu>
        <Fmmu>MBoxState</Fmmu>
        <Sm MinSize="34" MaxSize="128" DefaultSize="128" StartAddress="#x1000" ControlByte="#x26" Enable="1">MBoxOut</Sm>
        <Sm MinSize="34" MaxSize="128" DefaultSize="128" StartAddress="#x1080" ControlByte="#x22" Enable="1">MBoxIn</Sm>
        <Sm DefaultSize="6" StartAddress="#x1100" ControlByte="#x64" Enable="1">Outputs</Sm>
        <Sm DefaultSize="10" StartAddress="#x1180" ControlByte="#x20" Enable="1">Inputs</Sm>
        <RxPdo Mandatory="1" Sm="2">
          <Index>#x1600</Index>
          <Name>Drive command</Name>
          <Entry>
            <Index>#x6040</Index>
            <SubIndex>0</SubIndex>
            <BitLen>16</BitLen>
            <Name>Controlword</Name>
            <DataType>UINT</DataType>
          </Entry>
          <Entry>
            <Index>#x2014</Index>
            <SubIndex>0</SubIndex>
            <BitLen>32</BitLen>
            <Name>Voltage command (uV)</Name>
            <DataType>DINT</DataType>
          </Entry>
        </RxPdo>
        <TxPdo Mandatory="1" Sm="3">
          <Index>#x1A00</Index>
          <Name>Drive feedback</Name>
          <Entry>
            <Index>#x6041</Index>
            <SubIndex>0</SubIndex>
            <BitLen>16</BitLen>
            <Name>Statusword</Name>
            <DataType>UINT</DataType>
          </Entry>
          <Entry>
            <Index>#x6064</Index>
            <SubIndex>0</SubIndex>
            <BitLen>32</BitLen>
            <Name>Encoder counter register (raw)</Name>
            <DataType>DINT</DataType>
          </Entry>
          <Entry>
            <Index>#x2013</Index>
            <SubIndex>0</SubIndex>
            <BitLen>16</BitLen>
            <Name>Force sensor (mV)</Name>
            <DataType>INT</DataType>
          </Entry>
          <Entry>
            <Index>#x603F</Index>
            <SubIndex>0</SubIndex>
            <BitLen>16</BitLen>
            <Name>Error code</Name>
            <DataType>UINT</DataType>
          </Entry>
        </TxPdo>
        <Mailbox DataLinkLayer="true">
          <CoE SdoInfo="false" PdoAssign="true" PdoConfig="true" CompleteAccess="true" SegmentedSdo="true"/>
        </Mailbox>
        <Dc>
          <OpMode>
            <Name>FreeRun</Name>
            <Desc>Free run (no SYNC0)</Desc>
            <AssignActivate>#x0000</AssignActivate>
          </OpMode>
          <OpMode>
            <Name>DC</Name>
            <Desc>DC synchronous (SYNC0 at the loop period)</Desc>
            <AssignActivate>#x0300</AssignActivate>
            <CycleTimeSync0 Factor="1">0</CycleTimeSync0>
            <ShiftTimeSync0>0</ShiftTimeSync0>
          </OpMode>
        </Dc>
        <Eeprom>
          <ByteSize>2048</ByteSize>
          <ConfigData>80000000E8030000000000000000</ConfigData>
        </Eeprom>
      </Device>
    </Devices>
  </Descriptions>
</EtherCATInfo>
