/*
 * trr_hand.ino - reference firmware: framed serial protocol v1/v2 -> PCA9685 hobby servos.
 *
 * Receives protocol v1 or v2 frames on the USB serial port, clamps every joint to its own
 * limits, maps centidegrees to a 600-2400 us pulse (trr_servo.c) and drives one PCA9685 channel
 * per joint at 50 Hz. With no valid frame for 250 ms it moves every joint to the safe pose.
 * Every v2 frame is answered on the same port (sequence number, result, state); v2 targets
 * that arrive too late (a backlog read after the loop stalled) are refused as stale. A servo
 * driver that stops acknowledging on I2C is reported as the state "fault".
 *
 * The parser, mapping and failsafe are plain C (trr_proto.c, trr_servo.c) and are tested on
 * the host (host_test.c, tests/firmware_bridge/test_firmware.py). This file only glues them
 * to the Arduino core: Serial, millis() and Wire.
 *
 * The Arduino IDE wants the sketch in a folder of the same name: copy this folder to
 * trr_hand/ (host_test.c compiles to nothing there, it is wrapped in #ifndef ARDUINO).
 *
 * Wiring: PCA9685 on I2C (SDA/SCL), address 0x40, servo power from its own 5-6 V supply;
 * channel i drives joint i in the bundle's joint order (thumb CMC, MCP, IP, index MCP, ...).
 * Calibrate trr_default_joints in trr_servo.c for your hand before powering the servos.
 */
#include <Arduino.h>
#include <Wire.h>

#include "trr_proto.h"
#include "trr_servo.h"

#define TRR_BAUD 115200
#define TRR_N_JOINTS 15
#define PCA9685_ADDR 0x40
#define PCA9685_MODE1 0x00
#define PCA9685_MODE2 0x01
#define PCA9685_LED0_ON_L 0x06
#define PCA9685_PRESCALE 0xFE
#define PCA9685_OSC_HZ 25000000UL
#define SERVO_HZ 50UL
#define SERVO_PERIOD_US (1000000UL / SERVO_HZ)

static trr_parser_t parser;
static trr_servo_t servo;
static uint8_t answer[TRR_MAX_ANSWER_FRAME];

static void i2c_end(void)
{
    /* 0 = acknowledged; anything else (no PCA9685, bus stuck) is reported to the host */
    servo.fault = Wire.endTransmission() != 0;
}

static void pca_write(uint8_t reg, uint8_t value)
{
    Wire.beginTransmission(PCA9685_ADDR);
    Wire.write(reg);
    Wire.write(value);
    i2c_end();
}

static void pca_begin(void)
{
    /* prescale = round(osc / (4096 * f)) - 1; 121 for 50 Hz with the 25 MHz oscillator */
    uint8_t prescale = (uint8_t)((PCA9685_OSC_HZ + 2048UL * SERVO_HZ) / (4096UL * SERVO_HZ) - 1UL);
    pca_write(PCA9685_MODE1, 0x10);      /* sleep: the prescaler is writable only asleep */
    pca_write(PCA9685_PRESCALE, prescale);
    pca_write(PCA9685_MODE1, 0x20);      /* wake, register auto-increment */
    delay(1);
    pca_write(PCA9685_MODE1, 0xA0);      /* restart PWM channels */
    pca_write(PCA9685_MODE2, 0x04);      /* totem-pole outputs */
}

static void pca_set_pulse_us(uint8_t channel, uint16_t pulse_us)
{
    uint16_t off = (uint16_t)(((uint32_t)pulse_us * 4096UL) / SERVO_PERIOD_US);
    Wire.beginTransmission(PCA9685_ADDR);
    Wire.write((uint8_t)(PCA9685_LED0_ON_L + 4 * channel));
    Wire.write(0);                        /* ON at tick 0 */
    Wire.write(0);
    Wire.write((uint8_t)(off & 0xFF));    /* OFF after the pulse */
    Wire.write((uint8_t)(off >> 8));
    i2c_end();
}

static void output_pulses(void)
{
    uint8_t i;
    if (!servo.changed) {
        return;
    }
    servo.changed = 0;
    for (i = 0; i < servo.n_joints; ++i) {
        pca_set_pulse_us(i, servo.pulse_us[i]);
    }
}

void setup(void)
{
    trr_parser_init(&parser);
    trr_servo_init(&servo, trr_default_joints, TRR_N_JOINTS, millis());
    Wire.begin();
    pca_begin();
    output_pulses(); /* start in the safe pose */
    Serial.begin(TRR_BAUD);
}

void loop(void)
{
    while (Serial.available() > 0) {
        int c = Serial.read();
        if (c < 0) {
            break;
        }
        if (trr_parser_feed(&parser, (uint8_t)c) == TRR_OK) {
            trr_servo_event_t ev = trr_servo_on_message(&servo, &parser.msg, millis());
            size_t n = trr_servo_answer(&servo, &parser.msg, ev, answer, sizeof(answer));
            if (n > 0) {
                Serial.write(answer, n);
            }
        }
    }
    trr_servo_tick(&servo, millis());
    output_pulses();
}
